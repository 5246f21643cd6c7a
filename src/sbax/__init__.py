"""sbax: large-scale nonlinear least squares and bundle adjustment.

The names below are imported on first use, so that ``import sbax`` (and the command line's
error paths) stay fast.

>>> import sbax
>>> sbax.Problem.__name__
'Problem'
"""

from importlib import import_module

_EXPORTS = {
    "Problem": "sbax.problem",
    "AutodiffResidual": "sbax.residuals",
    "solve": "sbax.solver",
    "SolverOptions": "sbax.solver",
    "ExecutionOptions": "sbax.solver",
    "Method": "sbax.solver",
    "TrustRegionOptions": "sbax.minimizers",
    "LinearSolverOptions": "sbax.linear_solvers",
    "DecompositionOptions": "sbax.decomposition",
    "Descriptor": "sbax.decomposition",
    "BlockDescriptor": "sbax.decomposition",
    "load_scene": "sbax.io.formats",
    "save_scene": "sbax.io.formats",
    "problem_from_scene": "sbax.ba",
    "scene_with_values": "sbax.ba",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name == "__version__":
        from sbax.version import version

        return version()
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'sbax' has no attribute {name!r}")
