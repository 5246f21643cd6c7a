"""Shared helpers for the text readers: opening compressed files, fast token parsing and
mapping a token back to its line when something is wrong."""

from __future__ import annotations

import bz2
import contextlib
import functools
import gzip
import io
import os
import re
import stat
import tempfile
import warnings
import zlib
from pathlib import Path

import numpy as np

from sbax.errors import SbaxInputError

_TOKEN = re.compile(rb"\S+")  # ASCII whitespace separates tokens, as in NumPy's parser
_TOKEN_TEXT = re.compile(r"[^ \t\n\r\f\v]+")


MAX_BYTES_PER_NUMBER = 64  # a number and its separator in any scene file; %.17g needs at most 25
MAX_COMPRESSION_RATIO = 32  # scene files compress 2-4x (ladybug-49: 3.4 gzip, 3.9 bz2); far more is a bomb
PREFIX_BYTES = 1 << 16  # what a format's header must fit in
_READ_CHUNK = 1 << 20
_WHITESPACE = np.zeros(256, dtype=bool)
_WHITESPACE[[9, 10, 11, 12, 13, 32]] = True


def _open_regular(path: Path) -> tuple[int, int]:
    """Opens a regular file without blocking (a FIFO never hangs the open); returns (fd, size)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise SbaxInputError(str(path), "no such file") from None
    except IsADirectoryError:
        raise SbaxInputError(str(path), "is a directory, expected a file") from None
    except OSError as exc:
        raise SbaxInputError(str(path), f"cannot open: {exc.strerror or exc}") from None
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        os.close(fd)
        if stat.S_ISDIR(info.st_mode):
            raise SbaxInputError(str(path), "is a directory, expected a file")
        raise SbaxInputError(str(path),
                             f"is {_file_kind(info.st_mode)}, not a regular file: only regular files are read")
    if hasattr(os, "O_NONBLOCK"):
        os.set_blocking(fd, True)
    return fd, info.st_size


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "a special file"


@contextlib.contextmanager
def _opened(path: Path):
    """(the file's bytes as a binary stream, decompressed by suffix ``.bz2`` / ``.gz``; whether it is
    compressed; its size on disk) of a regular file (:func:`_open_regular`)."""
    fd, size = _open_regular(path)
    with os.fdopen(fd, "rb") as raw:
        if path.suffix in (".bz2", ".gz"):
            opener = bz2.open if path.suffix == ".bz2" else gzip.open
            with opener(raw, "rb") as f:
                yield f, True, size
        else:
            yield raw, False, size


def count_tokens(chunk: bytes, after_space: bool = True) -> tuple[int, bool]:
    """Whitespace-separated tokens starting in ``chunk`` (``after_space``: the byte before it
    was whitespace); returns the count and whether ``chunk`` ends in whitespace."""
    if not chunk:
        return 0, after_space
    ws = _WHITESPACE[np.frombuffer(chunk, dtype=np.uint8)]
    starts = int(np.count_nonzero(~ws[1:] & ws[:-1])) + int(after_space and not ws[0])
    return starts, bool(ws[-1])


def read_bytes(path: str | os.PathLike, *, limit=None) -> bytes:
    """Reads a regular file, decompressing ``.bz2`` and ``.gz`` by suffix, within bounds.

    Only regular files are read (a FIFO or a device is refused at once). ``limit(prefix)``,
    given the first :data:`PREFIX_BYTES` bytes (decompressed), returns the largest size the
    format's header can justify; a larger file is refused before it is read. When it returns
    None (no usable header) only those first bytes are returned: the parser then says what is
    wrong with the header, and nothing after it is read. Decompressed data is also
    refused as soon as it holds fewer than one token per :data:`MAX_BYTES_PER_NUMBER` bytes or
    grows past :data:`MAX_COMPRESSION_RATIO` times the compressed size (+ 1 MiB), so a
    decompression bomb stops within a MiB of those bounds, whatever its header claims.
    """
    path = Path(path)
    try:
        with _opened(path) as (raw, compressed, size):
            if compressed:
                return _read_decompressed(path, raw, limit, MAX_COMPRESSION_RATIO * size + _READ_CHUNK)
            head = raw.read(min(size, PREFIX_BYTES))
            if limit is not None and size > len(head):
                justified = limit(head)
                if justified is None:
                    return head
                if size > justified:
                    raise SbaxInputError(str(path), f"the file has {size} bytes, more than its header can justify "
                                                    f"({justified} bytes at most); "
                                                    "is it truncated at the top or padded?")
            return head + raw.read(max(0, size - len(head))) if size > len(head) else head
    except SbaxInputError:
        raise
    except MemoryError:
        raise SbaxInputError(str(path), "not enough memory to read it") from None
    except (OSError, EOFError, ValueError, zlib.error) as exc:  # corrupt compressed stream
        raise SbaxInputError(str(path), f"cannot read: {exc}") from None


def _read_decompressed(path: Path, f, limit, max_size: int) -> bytes:
    out = bytearray()
    justified, tokens, after_space = None, 0, True
    while True:
        chunk = f.read(_READ_CHUNK)
        if not chunk:
            break
        out += chunk
        n, after_space = count_tokens(chunk, after_space)
        tokens += n
        if limit is not None and justified is None and len(out) >= PREFIX_BYTES:
            justified = limit(bytes(out[:PREFIX_BYTES]))
            if justified is None:  # no usable header: the parser reports it from the first bytes
                return bytes(out[:PREFIX_BYTES])
        if justified is not None and justified < len(out):
            raise SbaxInputError(str(path), f"decompresses to more than {justified} bytes, more than its header can "
                                            "justify (a decompression bomb?); refused")
        if len(out) > max_size:
            raise SbaxInputError(str(path), f"decompresses to more than {MAX_COMPRESSION_RATIO} times its size "
                                            "(a decompression bomb?); refused")
        if len(out) > MAX_BYTES_PER_NUMBER * tokens + PREFIX_BYTES:
            raise SbaxInputError(str(path), f"decompresses to {len(out)} bytes holding {tokens} tokens, more than "
                                            f"{MAX_BYTES_PER_NUMBER} bytes per number: not a scene file, or a "
                                            "decompression bomb; refused")
    return bytes(out)


def _fromstring(text: str | bytes) -> np.ndarray | None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return np.fromstring(text, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            return None


def to_float(token: str | bytes) -> float:
    """One number token, in the grammar of :func:`parse_numbers` (NumPy's C parser: no
    underscores, no hexadecimal, no Unicode digits), whatever path reads it. ValueError if
    it is not one."""
    text = token.decode("latin-1") if isinstance(token, bytes) else token
    if not text or text.isspace() or any(c.isspace() for c in text):
        raise ValueError(f"not a number: {text[:40]!r}")
    values = _fromstring(text)
    if values is None or values.size != 1:
        raise ValueError(f"not a number: {text[:40]!r}")
    return float(values[0])


_INTEGER = re.compile(r"[+-]?[0-9]+", re.ASCII)


def to_int(token: str | bytes) -> int:
    """One integer token: optional sign and ASCII digits only (no underscores). ValueError if not."""
    text = token.decode("latin-1") if isinstance(token, bytes) else token
    if not _INTEGER.fullmatch(text):
        raise ValueError(f"not an integer: {text[:40]!r}")
    return int(text)


STREAM_CHUNK = 1 << 23  # bytes of text parsed at a time by read_numbers
_SEPARATORS = tuple(bytes([c]) for c in (32, 10, 9, 13, 11, 12))


def read_numbers(path: str | os.PathLike, expected_count) -> np.ndarray | None:
    """All whitespace-separated numbers of a file (plain, ``.bz2`` or ``.gz``), parsed a chunk of
    :data:`STREAM_CHUNK` bytes at a time into one array of the count the file's header gives:
    ``expected_count(head)`` of its first :data:`PREFIX_BYTES` bytes (decompressed), None where
    the header is not usable. The file's text is never in memory whole, only a chunk of it beside
    the numbers: at 3M BAL observations, 150 MB less at the peak than :func:`read_bytes` and
    :func:`parse_numbers`, which also grows its array as it goes.

    The same numbers as :func:`parse_numbers` (each chunk ends at whitespace, so every token is
    parsed whole by the same C parser). None wherever anything is not as expected: a token that
    is not a number, another count, more bytes than :data:`MAX_BYTES_PER_NUMBER` per number or
    :data:`MAX_COMPRESSION_RATIO` times the compressed size (a decompression bomb), a read
    error. The caller then reads the file whole, whose checks say what is wrong and where."""
    try:
        with _opened(Path(path)) as (f, compressed, size):
            return _stream_numbers(f, expected_count, MAX_COMPRESSION_RATIO * size + _READ_CHUNK if compressed else size)
    except (OSError, EOFError, ValueError, MemoryError, zlib.error):
        return None


def _stream_numbers(f, expected_count, max_size: int) -> np.ndarray | None:
    """:func:`read_numbers` of the open (decompressed) stream ``f`` of at most ``max_size`` bytes."""
    head = f.read(PREFIX_BYTES)
    count = expected_count(head) if head else None
    # a number takes two bytes at least (a digit and a separator): more than the bytes can hold is
    # a header that lies, which the whole-file path reports without allocating for it
    if count is None or count > max_size // 2 + 1:
        return None
    limit = min(MAX_BYTES_PER_NUMBER * count + PREFIX_BYTES, max_size)
    values = np.empty(count)
    filled, total, carry, chunk = 0, len(head), b"", head
    while True:
        end = not chunk
        text = carry + chunk
        if end:
            piece, carry = text, b""
        else:
            cut = max(text.rfind(c) for c in _SEPARATORS)
            piece, carry = (text[: cut + 1], text[cut + 1 :]) if cut >= 0 else (b"", text)
            if len(carry) > MAX_BYTES_PER_NUMBER:
                return None  # a token longer than any number
        del text
        if piece and not piece.isspace():
            numbers = _fromstring(piece)
            if numbers is None or filled + numbers.size > count:
                return None
            values[filled : filled + numbers.size] = numbers
            filled += numbers.size
        if end:
            return values if filled == count else None
        chunk = f.read(STREAM_CHUNK)
        total += len(chunk)
        if total > limit:
            return None


def parse_numbers(data: bytes) -> np.ndarray:
    """Parses all whitespace-separated numbers at C speed.

    Parsing stops before the first token that is not a number; the caller compares the count
    with what it expects and calls :func:`line_of_token` to say where it stopped. Whatever the
    file's size, a token is a number exactly when :func:`to_float` accepts it.
    """
    if not data or data.isspace():
        return np.empty(0)
    values = _fromstring(data)  # the bytes as they are: a decoded copy would double the file in memory
    if values is not None:
        return values
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    # Error path: parse line-aligned chunks to find the first one that fails, then its tokens.
    parts, start, chunk = [], 0, 1 << 20
    while start < len(text):
        stop = text.find("\n", min(len(text), start + chunk))
        stop = len(text) if stop < 0 else stop + 1
        piece = text[start:stop]
        values = _fromstring(piece) if piece.strip() else np.empty(0)
        if values is None:
            good, failed = [], False
            for token in _TOKEN_TEXT.findall(piece):
                try:
                    good.append(to_float(token))
                except ValueError:
                    failed = True
                    break
            parts.append(np.array(good, dtype=np.float64))
            if failed:
                break
        else:
            parts.append(values)
        start = stop
    return np.concatenate(parts) if parts else np.empty(0)


def line_of_token(data: bytes, token: int) -> tuple[int, str]:
    """Returns the 1-based line of token number ``token`` (0-based) and the token itself.

    Only used on the error path; if the file has fewer tokens the last line is returned
    with an empty token.
    """
    for k, match in enumerate(_TOKEN.finditer(data)):
        if k == token:
            line = data.count(b"\n", 0, match.start()) + 1
            return line, match.group().decode("latin-1")
    return data.count(b"\n") + (0 if data.endswith(b"\n") else 1), ""


def quiet_floating(reader):
    """Runs a reader with NumPy's floating-point warnings off: a corrupt file makes casts and
    products overflow or go invalid, and the reader reports what is wrong itself (one line,
    SbaxInputError) after checking the values, so the warnings would only be noise before it."""

    @functools.wraps(reader)
    def wrapper(*args, **kwargs):
        with np.errstate(all="ignore"):
            return reader(*args, **kwargs)

    return wrapper


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, *, make_parents: bool = True):
    """Yields a temporary path beside ``path`` (same suffix) to write; when the block ends it
    is renamed over ``path``, so a reader never sees a half-written file. On any exception
    (also KeyboardInterrupt, and SIGTERM under the command line) the temporary file is removed
    and ``path`` is left as it was. A symbolic link is followed: its target is replaced and the
    link kept."""
    path = Path(os.path.realpath(path))
    if make_parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    try:
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(path: str | os.PathLike, payload_writer) -> None:
    """Writes through ``payload_writer(binary_file)`` into a temporary file beside ``path``,
    then renames it over ``path`` (see :func:`atomic_output`); ``.bz2`` and ``.gz`` compress."""
    with atomic_output(path) as tmp:
        suffix = Path(os.path.realpath(path)).suffix
        with open(tmp, "wb") as raw:
            if suffix == ".bz2":
                with bz2.open(raw, "wb") as f:
                    payload_writer(f)
            elif suffix == ".gz":
                with gzip.GzipFile(filename="", mode="wb", fileobj=raw) as f:  # no temporary name inside
                    payload_writer(f)
            else:
                buffered = io.BufferedWriter(raw, buffer_size=1 << 20)
                payload_writer(buffered)
                buffered.flush()
                buffered.detach()


def format_rows(f, fmt: str, values: np.ndarray, chunk: int = 65536) -> None:
    """Writes ``values [rows, cols]`` with the printf-style row format ``fmt`` (ending in a
    newline), in chunks so that formatting runs in C and memory stays bounded."""
    values = np.asarray(values)
    for start in range(0, values.shape[0], chunk):
        block = values[start : start + chunk]
        f.write(((fmt * block.shape[0]) % tuple(block.ravel().tolist())).encode("ascii"))


# --------------------------------------------------------------------------------------------
# Tokens: whole-buffer parsing with numpy; a token is only located on the error path.
# --------------------------------------------------------------------------------------------


def token_starts(data: bytes) -> np.ndarray:
    """Byte offsets where whitespace-separated tokens start."""
    ws = _WHITESPACE[np.frombuffer(data, dtype=np.uint8)]
    start = ~ws
    start[1:] &= ws[:-1]
    return np.flatnonzero(start)


def parse_tokens(data: bytes, starts: np.ndarray | None = None) -> tuple[np.ndarray, int | None]:
    """All tokens as float64, at C speed. Returns ``(values, bad)``: ``bad`` is the index of
    the first token that is not a number (``values`` then holds the tokens before it)."""
    if starts is None:
        starts = token_starts(data)
    try:
        values = parse_numbers(data)
    except ValueError:  # recent NumPy raises where older versions stopped with a warning
        values = None
    if values is not None and values.size == starts.size:
        return values, None
    for k, match in enumerate(_TOKEN.finditer(data)):  # error path only
        try:
            to_float(match.group())
        except ValueError:
            return np.array([to_float(t) for t in data[: match.start()].split()]), k
    return (values if values is not None else np.empty(0)), (values.size if values is not None else 0)


def locate_token(data: bytes, starts: np.ndarray, k: int) -> tuple[int, str]:
    """1-based line of token ``k`` and its text (the last line and ``''`` past the end)."""
    if k >= starts.size:
        return data.count(b"\n") + (0 if data.endswith(b"\n") else 1), ""
    pos = int(starts[k])
    match = _TOKEN.match(data, pos)
    return data.count(b"\n", 0, pos) + 1, match.group().decode("latin-1")[:40] if match else ""


def ragged_index(starts: np.ndarray, lengths: np.ndarray, stride: int = 1) -> np.ndarray:
    """Concatenation of ``starts[i] + stride * arange(lengths[i])`` without a Python loop."""
    lengths = np.asarray(lengths, dtype=np.int64)
    total = int(lengths.sum())
    before = np.cumsum(lengths) - lengths
    return np.repeat(np.asarray(starts, dtype=np.int64) - stride * before, lengths) + stride * np.arange(total)


def write_ragged(f, head_fmt: str, head: np.ndarray, elem_fmt: str, elems: np.ndarray, lengths: np.ndarray,
                 chunk: int = 1 << 18) -> None:
    """Writes one line per row: ``head_fmt`` with ``head[i]`` then ``lengths[i]`` times
    ``elem_fmt`` with consecutive rows of ``elems``. Formatting runs in C, a chunk at a time;
    integer columns are formatted with ``%d`` from exact float64 values."""
    head = np.asarray(head, dtype=np.float64)
    elems = np.asarray(elems, dtype=np.float64).reshape(-1, elem_fmt.count("%") or 1)
    lengths = np.asarray(lengths, dtype=np.int64)
    n, h = head.shape
    e = elems.shape[1]
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    i = 0
    while i < n:
        j = int(np.searchsorted(offsets, offsets[i] + chunk, side="right")) - 1
        j = min(max(j, i + 1), n, i + chunk)
        L = lengths[i:j]
        fmt = "".join([head_fmt + elem_fmt * length + "\n" for length in L.tolist()])
        sizes = h + e * L
        row_start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        flat = np.empty(int(sizes.sum()), dtype=np.float64)
        flat[(row_start[:, None] + np.arange(h)).ravel()] = head[i:j].ravel()
        pos = ragged_index(row_start + h, L, e)
        flat[(pos[:, None] + np.arange(e)).ravel()] = elems[offsets[i] : offsets[j]].ravel()
        f.write((fmt % tuple(flat.tolist())).encode("ascii"))
        i = j
