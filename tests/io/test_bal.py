"""BAL reader/writer and the command line's behaviour on bad input."""

from __future__ import annotations

import bz2
import gzip
import json
import subprocess
import sys

import numpy as np
import pytest

from sbax.errors import SbaxInputError
from sbax.io.bal import read_bal, write_bal
from tests.conftest import TINY

ARRAYS = ("rotations", "translations", "intrinsics", "points", "observations", "camera_index", "point_index")


def sbax(*args, check=False):
    return subprocess.run([sys.executable, "-m", "sbax.cli", *map(str, args)], capture_output=True, text=True,
                          check=check)


def test_info_ladybug_matches_ceres(ladybug):
    out = sbax("info", ladybug, "--json", check=True)
    info = json.loads(out.stdout)
    assert (info["num_cameras"], info["num_points"], info["num_observations"]) == (49, 7776, 31843)
    # Ceres's initial cost for this file, printed to 10 significant digits: equal to the printed
    # precision (a sum of 31,843 terms differs across CPUs and thread counts in its last bits only).
    assert info["initial_cost"] == pytest.approx(8.509124607e05, rel=1e-9)


@pytest.mark.parametrize("suffix", [".txt", ".txt.bz2", ".txt.gz"])
def test_round_trip_is_bit_exact(ladybug_subset, tmp_path, suffix):
    scene = read_bal(ladybug_subset)
    path = tmp_path / f"out{suffix}"
    write_bal(path, scene)
    again = read_bal(path)
    for name in ARRAYS:
        assert np.array_equal(getattr(scene, name), getattr(again, name)), name
    if suffix == ".txt.bz2":
        assert bz2.open(path).read(3)
    if suffix == ".txt.gz":
        assert gzip.open(path).read(3)


def test_tiny_files_load():
    assert TINY, "tiny Dubrovnik cuts missing"
    for path in TINY:
        scene = read_bal(path)
        assert scene.num_observations >= 1


GOOD = "2 2 3\n0 0 1.0 2.0\n1 0 3.0 4.0\n1 1 5.0 6.0\n" + "0.1\n" * 18 + "1\n2\n3\n4\n5\n6\n"


def _write(tmp_path, text, name="bad.txt"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, line, words",
    [
        (GOOD.replace("1 0 3.0 4.0", "1 0 3.0 abc"), 3, "expected a number"),
        ("\n".join(GOOD.splitlines()[:10]) + "\n", 10, "truncated"),
        (GOOD.replace("1 1 5.0 6.0", "1 7 5.0 6.0"), 4, "point index 7 out of range"),
        (GOOD.replace("1 0 3.0 4.0", "5 0 3.0 4.0"), 3, "camera index 5 out of range"),
        (GOOD.replace("1 0 3.0 4.0", "1 0 nan 4.0"), 3, "non-finite"),
        (GOOD.replace("2 2 3", "2 2 2"), 25, "unexpected data after the last point"),
        (GOOD.replace("2 2 3", "2 2 4"), 28, "truncated"),
        (GOOD.replace("2 2 3", "2 -2 3"), 1, "non-negative integers"),
        (GOOD.replace("0 0 1.0 2.0", "0.5 0 1.0 2.0"), 2, "must be integers"),
        ("", 1, "empty"),
    ],
)
def test_bad_input_gives_one_line_and_exit_2(tmp_path, text, line, words):
    path = _write(tmp_path, text)
    with pytest.raises(SbaxInputError) as err:
        read_bal(path)
    assert str(path) in str(err.value) and words in str(err.value)
    assert err.value.line == line, str(err.value)
    out = sbax("info", path)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr
    assert f"{path}:{line}:" in lines[0]


def test_huge_header_fails_fast(tmp_path):
    path = _write(tmp_path, "1000000000000 1000000000000 1000000000000\n0 0 1 2\n")
    with pytest.raises(SbaxInputError, match="truncated"):
        read_bal(path)


def test_missing_file(tmp_path):
    out = sbax("info", tmp_path / "nope.txt")
    assert out.returncode == 2 and "no such file" in out.stderr


def test_scene_arrays_hold_no_view_of_the_parsed_file(ladybug_subset):
    """Every array of a read scene owns its memory or views one of no more than its own size: a view of
    the parsed numbers would keep the whole file's values alive through the solve."""
    scene = read_bal(ladybug_subset)
    for name, value in vars(scene).items():
        if isinstance(value, np.ndarray):
            base = value
            while isinstance(base.base, np.ndarray):
                base = base.base
            assert base.nbytes <= value.nbytes, name


def _whole_file_read(path):
    """read_bal through its whole-file path alone (the checked one it falls back to)."""
    import sbax.io.bal as bal

    streamed = bal.read_numbers
    bal.read_numbers = lambda *args, **kwargs: None
    try:
        return read_bal(path)
    finally:
        bal.read_numbers = streamed


@pytest.mark.parametrize("suffix", [".txt", ".txt.bz2"])
@pytest.mark.parametrize("chunk", [5, 64, 1 << 23])
def test_chunked_parse_reads_the_same_scene(ladybug_subset, tmp_path, monkeypatch, suffix, chunk):
    """The chunk-by-chunk parse gives the whole-file parse's arrays, to the bit, wherever the chunks
    end (5 bytes: inside most numbers, so nearly every chunk is carried into the next)."""
    import sbax.io._text as text

    path = tmp_path / f"scene{suffix}"
    write_bal(path, read_bal(ladybug_subset))
    expected = _whole_file_read(path)
    monkeypatch.setattr(text, "STREAM_CHUNK", chunk)
    scene = read_bal(path)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(scene, name), getattr(expected, name), err_msg=name)


def test_chunked_parse_holds_one_chunk_of_the_text(tmp_path, monkeypatch):
    """Reading a BAL file allocates its numbers, the scene's arrays and a few chunks of text at
    most, not the file's bytes (traced by tracemalloc, which NumPy reports its arrays to)."""
    import tracemalloc

    import sbax.io._text as text
    from sbax.synth import SceneKind, SynthSpec, generate_scene

    scene = generate_scene(SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=200, num_points=60_000, seed=1))
    path = tmp_path / "scene.txt"
    write_bal(path, scene)
    numbers = 3 + 4 * scene.num_observations + 9 * scene.num_cameras + 3 * scene.num_points
    arrays = sum(getattr(scene, name).nbytes for name in ARRAYS)
    monkeypatch.setattr(text, "STREAM_CHUNK", 1 << 20)
    assert path.stat().st_size > 8 * text.STREAM_CHUNK  # the text is many chunks
    tracemalloc.start()
    try:
        read_bal(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= 8 * numbers + arrays + 4 * text.STREAM_CHUNK + (1 << 20), peak
