"""DeepLM's stochastic domain decomposition: blocks and separators, epochs, global reinitialisation."""

from sbax.decomposition.descriptors import BlockDescriptor, Descriptor, DescriptorType, RigidBlockTransform
from sbax.decomposition.minimizer import DecompositionClustering, DecompositionOptions, DomainDecompositionMinimizer
from sbax.decomposition.partition import SEPARATOR, Partition, SeparatorRule, VariableGraph, check_partition
from sbax.decomposition.subproblem import SubproblemResult, SubproblemTask, extract, solve_subproblem

__all__ = [
    "BlockDescriptor", "DecompositionClustering", "DecompositionOptions", "Descriptor", "DescriptorType", "DomainDecompositionMinimizer", "Partition",
    "RigidBlockTransform", "SEPARATOR", "SeparatorRule", "SubproblemResult", "SubproblemTask", "VariableGraph", "check_partition",
    "extract", "solve_subproblem",
]
