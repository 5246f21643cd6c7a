"""Fuzzing the readers: mutated copies of the real files load as a valid scene or fail with
:class:`SbaxInputError` — no other exception, no hang, no allocation the file cannot justify.

The seeds are cut down at run time from the shared real data (never stored in the repository):
the tiny Dubrovnik BAL file, a 30-point cut of ladybug-49, 40-point cuts of two Bundler files
(the text as Bundler wrote it, with the count fixed), COLMAP text and binary models written
from 40-point cuts of crane-mast and AstroVision, and a libmv problem as it is. A mutation is a
short list of edits: bit flips, byte inserts and deletes, truncation, line duplication, deletion
and swaps, token replacement (NaN, Inf, 1e999, huge and negative integers, garbage), header
inflation (a count such as 10¹² in the header or in a binary count field), and binary words
(u32/u64/f64 values written over a field). Each input is loaded with a 10 s alarm against hangs
and ``tracemalloc`` against memory blow-up (NumPy reports its buffers to it); a warning (NumPy's
overflow and invalid-cast ones, printed before the one-line error) counts as a failure too. A scene that loads
must be consistent (indices in range, finite numbers) and must write back and read again to
the same arrays.

The same holds for compressed files that inflate without end (gzip and bz2 bombs behind no
header, a real scene, a header claiming 10⁸ of everything, or garbage): refused in one line,
with a few MiB allocated. Checkpoints are fuzzed too: one flipped bit at every byte of a real
``state.pt``, random flips, inserts, deletions and truncations, and forged files whose checksum
was recomputed after a field was replaced; each is refused with one line, or (a forged field
that is still valid) resumes without error.

``SBAX_FUZZ_EXAMPLES`` sets the examples per seed (default 250: 2000 inputs over the 8 seeds);
``SBAX_FUZZ_SEED`` makes Hypothesis draw a different, still reproducible, sequence.
"""

from __future__ import annotations

import bz2
import contextlib
import os
import signal
import struct
import tempfile
import tracemalloc
import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from sbax.errors import SbaxInputError
from sbax.io.bal import read_bal, write_bal
from sbax.io.colmap import read_colmap, write_colmap
from sbax.io.formats import load_scene, save_scene
from sbax.io.scene import Scene

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "bal"
EXAMPLES = int(os.environ.get("SBAX_FUZZ_EXAMPLES", "250"))
FUZZ_SEED = int(os.environ.get("SBAX_FUZZ_SEED", "0"))
MEMORY_LIMIT = 64 << 20  # bytes traced while loading one (at most ~100 KB) input
TIME_LIMIT_S = 10.0

FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=FUZZ_SEED == 0,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# --------------------------------------------------------------------------------------------
# Seeds: cut-downs of the real files.
# --------------------------------------------------------------------------------------------


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    return path


def subset_scene(scene: Scene, num_points: int) -> Scene:
    """The first ``num_points`` points with their observations and the cameras that see them
    (renumbered); extras are dropped."""
    keep_obs = scene.point_index < num_points
    cams_used = np.unique(scene.camera_index[keep_obs])
    cam_map = np.full(scene.num_cameras, -1, dtype=np.int64)
    cam_map[cams_used] = np.arange(cams_used.size)
    intr_used = np.unique(scene.camera_intrinsics_index[cams_used])
    intr_map = np.full(scene.intrinsics.shape[0], -1, dtype=np.int64)
    intr_map[intr_used] = np.arange(intr_used.size)
    return Scene(
        camera_model=scene.camera_model,
        rotations=scene.rotations[cams_used].copy(),
        translations=scene.translations[cams_used].copy(),
        intrinsics=scene.intrinsics[intr_used].copy(),
        camera_intrinsics_index=intr_map[scene.camera_intrinsics_index[cams_used]],
        points=scene.points[:num_points].copy(),
        observations=scene.observations[keep_obs].copy(),
        camera_index=cam_map[scene.camera_index[keep_obs]],
        point_index=scene.point_index[keep_obs].copy(),
    )


def bundler_cut(data: bytes, num_points: int) -> bytes:
    """The header, all cameras and the first points of a Bundler file, as written."""
    lines = data.split(b"\n")
    m, _ = (int(v) for v in lines[1].split())
    body = lines[2 : 2 + 5 * m] + lines[2 + 5 * m : 2 + 5 * m + 3 * num_points]
    return b"\n".join([lines[0], f"{m} {num_points}".encode(), *body]) + b"\n"


@lru_cache(maxsize=None)
def seed_files(name: str) -> tuple[tuple[str, bytes], ...]:
    """The files (name, bytes) of a seed; a COLMAP model is three files."""
    if name == "bal-tiny":
        return (("scene.txt", _need(DATA / "tiny" / "dubrovnik-3-7-pre.txt").read_bytes()),)
    if name == "bal-ladybug-cut":
        scene = subset_scene(read_bal(_need(DATA / "subsets" / "bal-ladybug-problem-49-7776-pre-shrink-1800.txt")), 30)
        return (("scene.txt", _written(lambda p: write_bal(p, scene), "scene.txt")),)
    if name == "bal-bz2":
        return (("scene.txt.bz2", bz2.compress(_need(DATA / "tiny" / "dubrovnik-3-7-18-pre.txt").read_bytes())),)
    if name in ("bundler-balbianello", "bundler-kermit"):
        src = "Balbianello.out" if name.endswith("balbianello") else "kermit_bundle.out"
        return (("scene.out", bundler_cut(_need(DATA / "bundler" / src).read_bytes(), 40)),)
    if name in ("colmap-text", "colmap-binary"):
        folder = "crane_mast_8imgs" if name == "colmap-text" else "astrovision_opnav_022"
        scene = subset_scene(read_colmap(_need(DATA / "colmap" / folder)), 40)
        with tempfile.TemporaryDirectory() as tmp:
            write_colmap(Path(tmp) / "model", scene, binary=name == "colmap-binary")
            return tuple((p.name, p.read_bytes()) for p in sorted((Path(tmp) / "model").iterdir()))
    if name == "libmv":
        return (("problem.bin", _need(DATA / "libmv" / "problem_01.bin").read_bytes()),)
    raise KeyError(name)


def _written(write, filename: str) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        write(Path(tmp) / filename)
        return (Path(tmp) / filename).read_bytes()


BINARY = {"colmap-binary", "libmv", "bal-bz2"}
SEEDS = ["bal-tiny", "bal-ladybug-cut", "bal-bz2", "bundler-balbianello", "bundler-kermit", "colmap-text",
         "colmap-binary", "libmv"]

# --------------------------------------------------------------------------------------------
# Mutations.
# --------------------------------------------------------------------------------------------

TOKENS = [b"nan", b"NaN", b"-nan", b"inf", b"-inf", b"Infinity", b"1e999", b"-1e999", b"1e-400", b"-1", b"-0", b"0",
          b"1e12", b"1000000000000", b"2147483648", b"4294967296", b"9223372036854775807", b"9223372036854775808",
          b"18446744073709551616", b"1e308", b"1.5", b"0.5", b"+1", b"1_0", b"0x10", b"1e", b"--1", b"abc", b"#",
          b"", b"\x00", b"\xff\xfe", b"9" * 400, b"SIMPLE_RADIAL", b"PINHOLE", b"OPENCV_FISHEYE"]
COUNTS = [b"1000000000000", b"1e12", b"4294967296", b"2147483647", b"99999999", b"-1", b"0", b"1e300", b"nan"]
WORDS = [0, 1, 2, 255, 2**31 - 1, 2**31, 2**32 - 1, 10**6, 10**12, 2**62, 2**63 - 1, 2**63, 2**64 - 1]
FLOATS = [float("nan"), float("inf"), float("-inf"), 1e308, -1e308, 0.0, -0.0, 5e-324, 1e12]

_fraction = st.integers(0, 1 << 16).map(lambda k: k / (1 << 16))

_byte_ops = st.one_of(
    st.tuples(st.just("flip"), _fraction, st.integers(0, 7)),
    st.tuples(st.just("truncate"), _fraction),
    st.tuples(st.just("insert"), _fraction, st.one_of(st.binary(min_size=1, max_size=8), st.sampled_from(TOKENS))),
    st.tuples(st.just("delete"), _fraction, st.integers(1, 64)),
)
_text_ops = st.one_of(
    _byte_ops,
    st.tuples(st.just("token"), _fraction, st.sampled_from(TOKENS)),
    st.tuples(st.just("header"), st.integers(0, 15), st.sampled_from(COUNTS)),
    st.tuples(st.just("line_dup"), _fraction),
    st.tuples(st.just("line_del"), _fraction),
    st.tuples(st.just("line_swap"), _fraction, _fraction),
)
_binary_ops = st.one_of(
    _byte_ops,
    st.tuples(st.just("word"), _fraction, st.sampled_from([1, 4, 8]), st.sampled_from(WORDS)),
    st.tuples(st.just("float"), _fraction, st.sampled_from([4, 8]), st.sampled_from(FLOATS)),
    st.tuples(st.just("count"), st.integers(0, 1 << 16), st.sampled_from([4, 8]), st.sampled_from(WORDS)),
)


def _tokens(data: bytes) -> list[tuple[int, int]]:
    import re

    return [(m.start(), m.end()) for m in re.finditer(rb"\S+", data)]


def count_fields(seed_name: str, filename: str, data: bytes) -> list[int]:
    """Byte offsets of the count fields of a binary seed (where a header inflation bites)."""
    if seed_name == "libmv":
        e = "<" if data[:1] == b"v" else ">"
        out, off = [34], 34
        for record in (4 + 48, 4 + 12, 16):
            n = struct.unpack_from(e + "i", data, off)[0]
            off += 4 + n * record
            out.append(off)
        return out[:3]
    if seed_name != "colmap-binary":
        return [0]
    out = [0]
    if filename == "images.bin":
        off = 8
        for _ in range(struct.unpack_from("<Q", data, 0)[0]):
            end = data.index(b"\0", off + 64)
            out.append(end + 1)
            off = end + 9 + 24 * struct.unpack_from("<Q", data, end + 1)[0]
    elif filename == "points3D.bin":
        off = 8
        for _ in range(struct.unpack_from("<Q", data, 0)[0]):
            out.append(off + 43)
            off += 51 + 8 * struct.unpack_from("<Q", data, off + 43)[0]
    return out


def mutate(data: bytes, op: tuple, fields: list[int] | None = None) -> bytes:
    """Applies one edit; positions are fractions of the length so that the op list shrinks well."""
    kind = op[0]
    at = lambda frac: min(int(frac * len(data)), max(len(data) - 1, 0))  # noqa: E731
    if kind == "flip":
        if not data:
            return data
        i = at(op[1])
        return data[:i] + bytes([data[i] ^ (1 << op[2])]) + data[i + 1 :]
    if kind == "truncate":
        return data[: int(op[1] * len(data))]
    if kind == "insert":
        i = int(op[1] * len(data))
        return data[:i] + op[2] + data[i:]
    if kind == "delete":
        i = at(op[1])
        return data[:i] + data[i + op[2] :]
    if kind in ("token", "header"):
        toks = _tokens(data)
        if not toks:
            return data
        k = min(int(op[1] * len(toks)), len(toks) - 1) if kind == "token" else min(op[1], len(toks) - 1)
        a, b = toks[k]
        return data[:a] + op[2] + data[b:]
    if kind in ("line_dup", "line_del", "line_swap"):
        lines = data.split(b"\n")
        i = min(int(op[1] * len(lines)), len(lines) - 1)
        if kind == "line_dup":
            lines.insert(i, lines[i])
        elif kind == "line_del":
            del lines[i]
        else:
            j = min(int(op[2] * len(lines)), len(lines) - 1)
            lines[i], lines[j] = lines[j], lines[i]
        return b"\n".join(lines)
    if kind in ("word", "float", "count"):
        size = op[2]
        if kind == "count":
            fields = fields or [0]
            i = fields[op[1] % len(fields)]
        else:
            i = at(op[1])
        if kind == "float":
            with np.errstate(over="ignore"):  # 1e308 as float32 is inf
                word = np.array(op[3], dtype="<f4" if size == 4 else "<f8").tobytes()
        else:
            word = (op[3] % (1 << (8 * size))).to_bytes(size, "little")
        return data[:i] + word + data[i + size :]
    raise ValueError(kind)


def mutated_files(seed_name: str, ops: list[tuple[int, tuple]]) -> list[tuple[str, bytes]]:
    """The seed's files with each (file choice, op) applied in turn."""
    files = [list(f) for f in seed_files(seed_name)]
    for which, op in ops:
        entry = files[which % len(files)]
        fields = None
        if op[0] == "count":
            try:
                fields = count_fields(seed_name, entry[0], entry[1])
            except (struct.error, ValueError, OverflowError):  # an earlier op broke the layout
                fields = [0]
        entry[1] = mutate(entry[1], op, fields)
    return [(name, data) for name, data in files]


# --------------------------------------------------------------------------------------------
# The property.
# --------------------------------------------------------------------------------------------


class LoadTimeout(Exception):
    pass


@contextlib.contextmanager
def alarm(seconds: float):
    def on_alarm(signum, frame):
        raise LoadTimeout(f"load took more than {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def check_scene(scene: Scene) -> None:
    """A loaded scene is internally consistent."""
    m, n, q, k = scene.num_cameras, scene.num_points, scene.num_observations, scene.intrinsics.shape[0]
    assert scene.rotations.shape == (m, 3) and scene.translations.shape == (m, 3)
    assert scene.points.shape == (n, 3) and scene.observations.shape == (q, 2)
    assert scene.camera_index.shape == (q,) and scene.point_index.shape == (q,)
    assert scene.camera_intrinsics_index.shape == (m,)
    for name in ("camera_index", "point_index", "camera_intrinsics_index"):
        assert getattr(scene, name).dtype == np.int64, name
    assert q == 0 or (0 <= scene.camera_index.min() and scene.camera_index.max() < m)
    assert q == 0 or (0 <= scene.point_index.min() and scene.point_index.max() < n)
    assert m == 0 or (0 <= scene.camera_intrinsics_index.min() and scene.camera_intrinsics_index.max() < k)
    for name in ("rotations", "translations", "intrinsics", "points", "observations"):
        assert np.all(np.isfinite(getattr(scene, name))), name


def load_checked(path: Path) -> Scene | None:
    """Loads ``path``; returns the scene, or None when it was rejected with SbaxInputError.
    Any other exception, a warning, a hang or a large allocation fails the test."""
    tracemalloc.reset_peak()
    try:
        with alarm(TIME_LIMIT_S), warnings.catch_warnings():
            warnings.simplefilter("error")  # a warning printed before the one-line error is a bug too
            scene = load_scene(path)
    except SbaxInputError as exc:
        message = str(exc)
        assert "\n" not in message, message
        assert message.startswith(str(path)), message  # names the file (a model's file for COLMAP)
        return None
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        assert peak < MEMORY_LIMIT, f"loading allocated {peak / 2**20:.0f} MiB"
    check_scene(scene)
    return scene


def roundtrip(scene: Scene, path: Path, seed_name: str, out_dir: Path) -> None:
    """A scene that loads writes back in its own format and reads back to the same arrays."""
    target = out_dir / ("roundtrip" + "".join(path.suffixes) if path.suffixes else "roundtrip_model")
    save_scene(target, scene, like=path)
    again = load_scene(target)
    check_scene(again)
    assert again.num_observations == scene.num_observations and again.num_points == scene.num_points
    np.testing.assert_array_equal(again.observations, scene.observations)
    np.testing.assert_array_equal(again.points, scene.points)
    np.testing.assert_array_equal(again.camera_index, scene.camera_index)
    np.testing.assert_array_equal(again.point_index, scene.point_index)


class Tally:
    """How many inputs each seed saw and what became of them (printed with -s)."""

    def __init__(self):
        self.counts: dict[str, dict[str, int]] = {}

    def add(self, seed_name: str, outcome: str) -> None:
        entry = self.counts.setdefault(seed_name, {"loaded": 0, "rejected": 0})
        entry[outcome] += 1


TALLY = Tally()


@pytest.fixture(scope="module")
def work_dir():
    if not (DATA / "MANIFEST.md").exists():
        pytest.skip(f"shared data not found at {DATA}")
    with tempfile.TemporaryDirectory(prefix="sbax-fuzz-") as tmp:
        tracemalloc.start()
        try:
            yield Path(tmp)
        finally:
            tracemalloc.stop()
            for name, c in sorted(TALLY.counts.items()):
                print(f"fuzz {name}: {c['loaded'] + c['rejected']} inputs, "
                      f"{c['loaded']} loaded, {c['rejected']} rejected")


def run_one(seed_name: str, ops, work: Path) -> None:
    files = mutated_files(seed_name, ops)
    case = work / "case"
    if case.exists():
        for p in case.iterdir():
            if p.is_dir():
                for q in p.iterdir():
                    q.unlink()
                p.rmdir()
            else:
                p.unlink()
    case.mkdir(exist_ok=True)
    if seed_name.startswith("colmap"):
        path = case / "model"
        path.mkdir()
        for name, data in files:
            (path / name).write_bytes(data)
    else:
        (name, data), = files
        path = case / name
        path.write_bytes(data)
    scene = load_checked(path)
    TALLY.add(seed_name, "rejected" if scene is None else "loaded")
    if scene is not None and seed_name != "libmv":  # sbax writes no libmv files
        roundtrip(scene, path, seed_name, case)


def _ops(seed_name: str):
    op = _binary_ops if seed_name in BINARY else _text_ops
    return st.lists(st.tuples(st.integers(0, 2), op), min_size=1, max_size=4)


@pytest.mark.parametrize("seed_name", SEEDS)
def test_fuzz_reader(seed_name, work_dir):
    seed_files(seed_name)  # skips when the data is absent

    @seed(FUZZ_SEED)
    @FUZZ
    @given(ops=_ops(seed_name))
    def fuzz(ops):
        run_one(seed_name, ops, work_dir)

    fuzz()


@pytest.mark.parametrize("seed_name", SEEDS)
def test_seed_loads(seed_name, work_dir):
    """The unmutated seeds load (so the fuzzing starts from valid files)."""
    run_one(seed_name, [], work_dir)
    assert TALLY.counts[seed_name]["loaded"] >= 1


# A header that claims 10¹² records must fail before anything of that size is allocated.
INFLATIONS = [
    ("bal-tiny", [(0, ("header", 2, b"1000000000000"))]),
    ("bal-tiny", [(0, ("header", 0, b"1000000000000"))]),
    ("bal-tiny", [(0, ("header", 1, b"1e12"))]),
    ("bundler-balbianello", [(0, ("header", 4, b"1000000000000"))]),  # tokens 0-3: '# Bundle file v0.3'
    ("bundler-balbianello", [(0, ("header", 5, b"1000000000000"))]),
    ("bundler-balbianello", [(0, ("header", 4 + 2 + 15 * 5 + 6, b"1000000000000"))]),  # first track length
    ("colmap-binary", [(0, ("count", 0, 8, 10**12))]),
    ("colmap-binary", [(1, ("count", 0, 8, 10**12))]),
    ("colmap-binary", [(1, ("count", 1, 8, 10**12))]),
    ("colmap-binary", [(2, ("count", 0, 8, 10**12))]),
    ("colmap-binary", [(2, ("count", 1, 8, 10**12))]),
    ("libmv", [(0, ("count", 0, 4, 2**31 - 1))]),
    ("libmv", [(0, ("count", 1, 4, 2**31 - 1))]),
    ("libmv", [(0, ("count", 2, 4, 2**31 - 1))]),
]


@pytest.mark.parametrize("seed_name,ops", INFLATIONS)
def test_inflated_header_is_rejected_without_allocating(seed_name, ops, work_dir):
    assert [d for _, d in mutated_files(seed_name, ops)] != [d for _, d in seed_files(seed_name)]
    before = TALLY.counts.get(seed_name, {}).get("rejected", 0)
    run_one(seed_name, ops, work_dir)
    assert TALLY.counts[seed_name]["rejected"] == before + 1


# --------------------------------------------------------------------------------------------
# Decompression bombs: refused within a MiB of the bounds, never inflated to the end.
# --------------------------------------------------------------------------------------------


def _members(compress, head: bytes, filler: bytes, count: int) -> bytes:
    """A multi-member gzip (or multi-stream bz2) file: ``head`` then ``count`` copies of ``filler``
    (each member compressed once, so a 64 MiB bomb is made in milliseconds)."""
    member = compress(filler)
    return compress(head) + member * count


TINY_BAL = DATA / "tiny" / "dubrovnik-3-7-pre.txt"
BOMB_FILLERS = {"spaces": b" " * (1 << 20), "zeros": b"0\n" * (1 << 19), "newlines": b"\n" * (1 << 20)}
BOMB_HEADS = {"none": b"", "tiny-scene": None, "huge-header": b"100000000 100000000 100000000\n",
              "garbage-header": b"abc def ghi\n"}


@pytest.mark.parametrize("suffix", [".gz", ".bz2"])
@pytest.mark.parametrize("filler", sorted(BOMB_FILLERS))
@pytest.mark.parametrize("head", sorted(BOMB_HEADS))
def test_decompression_bomb_is_refused_without_inflating_it(suffix, filler, head, work_dir):
    """64 MiB of spaces, zeros or newlines behind no header, a real scene, a header that claims
    10⁸ of everything, or garbage: refused with one line naming the file, in well under a
    second, with at most a few MiB allocated (the file would inflate to 64 MiB)."""
    import gzip

    compress = gzip.compress if suffix == ".gz" else bz2.compress
    head_bytes = BOMB_HEADS[head] if BOMB_HEADS[head] is not None else _need(TINY_BAL).read_bytes()
    path = work_dir / f"bomb-{head}-{filler}.txt{suffix}"
    path.write_bytes(_members(compress, head_bytes, BOMB_FILLERS[filler], 64))
    tracemalloc.reset_peak()
    before = tracemalloc.get_traced_memory()[0]
    with pytest.raises(SbaxInputError) as err, alarm(TIME_LIMIT_S):
        load_scene(path)
    peak = tracemalloc.get_traced_memory()[1] - before
    message = str(err.value)
    assert message.startswith(str(path)) and "\n" not in message
    assert any(words in message for words in ("bomb", "no header", "expected a number", "header counts")), message
    assert peak < 16 << 20, f"a bomb allocated {peak / 2**20:.0f} MiB"


def test_a_compressed_scene_still_reads(work_dir):
    """The bounds leave real files alone: the tiny scene, gzip and bz2, loads as the plain one."""
    import gzip

    data = _need(TINY_BAL).read_bytes()
    for suffix, compress in ((".gz", gzip.compress), (".bz2", bz2.compress)):
        path = work_dir / f"plain.txt{suffix}"
        path.write_bytes(compress(data))
        np.testing.assert_array_equal(load_scene(path).observations, read_bal(TINY_BAL).observations)


# --------------------------------------------------------------------------------------------
# Checkpoints: any change to state.pt is refused (the SHA-256 stored with the state), and a
# state whose checksum was recomputed is still checked field by field and by its cost.
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=None)
def checkpoint_seed():
    """(state.pt bytes, fingerprint, problem, trust-region options) of a 3-iteration LM solve of
    the tiny scene, checkpointed at every iteration."""
    from sbax.ba import problem_from_scene
    from sbax.checkpoint import Checkpointer, problem_fingerprint
    from sbax.minimizers import TrustRegionOptions
    from sbax.solver import SolverOptions, solve

    scene = read_bal(_need(TINY_BAL))
    options = SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=3))
    problem = problem_from_scene(scene)
    fingerprint = problem_fingerprint(problem, options.given())
    with tempfile.TemporaryDirectory() as tmp:
        checkpointer = Checkpointer(tmp, fingerprint)
        solve(problem, options, state_callbacks=[checkpointer])
        checkpointer.close()
        data = (Path(tmp) / "state.pt").read_bytes()
    return data, fingerprint, problem_from_scene(scene), options.trust_region


def _read_state(folder: Path, data: bytes):
    from sbax.checkpoint import read_checkpoint

    _, fingerprint, problem, options = checkpoint_seed()
    (folder / "state.pt").write_bytes(data)
    return read_checkpoint(folder, fingerprint, problem=problem, options=options)


def _refused(folder: Path, data: bytes) -> str:
    with pytest.raises(SbaxInputError) as err:
        _read_state(folder, data)
    message = str(err.value)
    assert "\n" not in message and message.startswith(str(folder / "state.pt")), message
    return message


def test_checkpoint_seed_reads(work_dir):
    folder = work_dir / "ck-seed"
    folder.mkdir(exist_ok=True)
    assert _read_state(folder, checkpoint_seed()[0]).iteration == 3


def test_every_single_bit_flip_in_a_checkpoint_is_refused(work_dir):
    """One flipped bit at every byte of state.pt (bit k mod 8 at byte k): the header, the
    checksum, the zip directory, the pickle and every tensor. None is resumed."""
    from sbax.checkpoint import read_checkpoint

    data, fingerprint, problem, options = checkpoint_seed()
    folder = work_dir / "ck-flips"
    folder.mkdir(exist_ok=True)
    (folder / "state.pt").write_bytes(data)
    reasons: dict[str, int] = {}
    fd = os.open(folder / "state.pt", os.O_WRONLY)
    try:
        for k in range(len(data)):
            os.pwrite(fd, bytes([data[k] ^ (1 << (k % 8))]), k)  # the byte flipped in place, then restored
            try:
                read_checkpoint(folder, fingerprint, problem=problem, options=options)
                message = "resumed"
            except SbaxInputError as exc:
                message = str(exc)
                assert "\n" not in message and message.startswith(str(folder / "state.pt")), message
            os.pwrite(fd, data[k:k + 1], k)
            reason = ("checksum" if "SHA-256" in message
                      else "header" if ("header" in message or "checksum line" in message) else message)
            reasons[reason] = reasons.get(reason, 0) + 1
    finally:
        os.close(fd)
    assert sum(reasons.values()) == len(data) > 1000
    assert set(reasons) <= {"checksum", "header"}, reasons
    assert read_checkpoint(folder, fingerprint, problem=problem, options=options).iteration == 3


@pytest.mark.parametrize("kind", ["bytes"])
def test_fuzz_checkpoint_bytes(kind, work_dir):
    """Random bit flips, inserts, deletions and truncations (up to 4) anywhere in state.pt:
    refused unless the bytes are unchanged."""
    data = checkpoint_seed()[0]
    folder = work_dir / "ck-fuzz"
    folder.mkdir(exist_ok=True)

    @seed(FUZZ_SEED)
    @FUZZ
    @given(ops=st.lists(_byte_ops, min_size=1, max_size=4))
    def fuzz(ops):
        mutated = data
        for op in ops:
            mutated = mutate(mutated, op)
        if mutated == data:
            assert _read_state(folder, mutated).iteration == 3
        else:
            _refused(folder, mutated)

    fuzz()


def _resigned(payload) -> bytes:
    """``payload`` written as a checkpoint whose checksum is recomputed (a forger's file)."""
    import hashlib
    import io

    import torch

    from sbax.checkpoint import MAGIC

    buffer = io.BytesIO()
    torch.save(payload, buffer)
    body = buffer.getvalue()
    return MAGIC + f"sha256 {hashlib.sha256(body).hexdigest()} {len(body)}\n".encode() + body


def _seed_payload():
    import io

    import torch

    data = checkpoint_seed()[0]
    return torch.load(io.BytesIO(data[data.index(b"\n", len(b"sbax-checkpoint 2\n")) + 1:]), weights_only=True)


def _field_values():
    import torch

    return st.sampled_from([
        None, 0, -5, 5, 2**70, 0.0, -1.0, 1e308, float("nan"), float("inf"), True, "x", b"x", [], {}, [1, 2],
        {"radius": 1.0}, torch.zeros(0), torch.zeros(3, 9), torch.zeros(3, 9, dtype=torch.int64),
        torch.full((7, 3), float("nan"), dtype=torch.float64), torch.zeros(2, 2, 2, dtype=torch.float64),
    ])


FIELDS = [("iteration",), ("cost",), ("initial_cost",), ("elapsed_s",), ("num_consecutive_invalid_steps",),
          ("values",), ("values", "cameras"), ("values", "points"), ("scaling",), ("scaling", "cameras"),
          ("strategy",), ("strategy", "radius"), ("strategy", "decrease_factor"), ("records",), ("phase_times",),
          ("components",), ("version",)]


def test_fuzz_resigned_checkpoint_fields(work_dir):
    """A checkpoint whose checksum was recomputed after a field was replaced (wrong type,
    shape, range, NaN, a missing key): refused with one line, or, where the value is valid,
    read back as a state that resumes (no traceback either way)."""
    import copy

    from sbax.solver import SolverOptions, solve

    folder = work_dir / "ck-fields"
    folder.mkdir(exist_ok=True)
    base = _seed_payload()

    @seed(FUZZ_SEED)
    @settings(max_examples=min(EXAMPLES, 100), deadline=None, database=None, derandomize=FUZZ_SEED == 0,
              suppress_health_check=[HealthCheck.too_slow])
    @given(edits=st.lists(st.tuples(st.sampled_from(FIELDS), st.one_of(st.just("delete"), _field_values())),
                          min_size=1, max_size=2))
    def fuzz(edits):
        payload = copy.deepcopy(base)
        for path, value in edits:
            node = payload["state"]
            for key in path[:-1]:
                node = node.get(key) if isinstance(node, dict) else None
            if not isinstance(node, dict):  # an earlier edit replaced the parent
                continue
            if isinstance(value, str) and value == "delete":
                node.pop(path[-1], None)
            else:
                node[path[-1]] = value
        try:
            state = _read_state(folder, _resigned(payload))
        except SbaxInputError as exc:
            assert "\n" not in str(exc)
            return
        _, _, problem, options = checkpoint_seed()
        solve(problem, SolverOptions(trust_region=options), resume=state)  # resumes without error

    fuzz()
