"""Small file helpers with no heavy imports (NumPy at most): bounded reading of untrusted files, atomic writes
that never replace what they do not own, JSON reading, action labels.

The deployable policy uses them on a controller without JAX, SciPy or pandas.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpen.deploy.limits import MAX_JSON_BYTES, MAX_JSON_DEPTH, MAX_MAGNITUDE

MIN_STD = 1e-8  # the smallest standard deviation a normalization is fitted with (smaller ones become 1)


class ModelFileError(ValueError):
    """A model or policy directory that is missing, corrupt, or of another format."""


class OutputError(ValueError):
    """An output path that would overwrite an input or something mpen did not write."""


def flatten_tree(tree: dict, prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a.b.c": leaf}, leaves unchanged (the naming of weights in safetensors files)."""
    out: dict[str, Any] = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(flatten_tree(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# --------------------------------------------------------------------------------------------------------
# reading untrusted files


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


MAGIC = (  # the first bytes of formats a data, sweep, model or policy file may turn out to be
    (b"\x1f\x8b", "gzip-compressed"),
    (b"\x28\xb5\x2f\xfd", "zstd-compressed"),
    (b"BZh", "bzip2-compressed"),
    (b"\xfd7zXZ\x00", "xz-compressed"),
    (b"PK\x03\x04", "a zip archive"),
    (b"PAR1", "a Parquet file"),
    (b"\x93NUMPY", "a NumPy .npy file"),
    (b"\x00\x00\x00", "binary (it starts with NUL bytes)"),
)


def sniff(head: bytes) -> str | None:
    """What the first bytes of a file say it is (compressed, an archive, binary), or None for other bytes."""
    for magic, name in MAGIC:
        if head.startswith(magic):
            return name
    return None


def check_input_file(
    path: Path,
    what: str,
    error: type[Exception],
    max_bytes: int | None = None,
    inside: Path | None = None,
    limit_name: str = "the limit",
) -> tuple[Path, os.stat_result]:
    """The file to open for an input ``path`` and its status, checked before anything is read; anything
    else raises ``error`` with one line: a missing file, a FIFO, device, socket or directory (said as what
    it is, also behind a symbolic link), a file larger than ``max_bytes`` (``limit_name`` says where that
    limit comes from). With ``inside``, a symbolic link is followed only to a file inside that directory
    (model and policy directories: a planted link must not read files the user never gave); without it, a
    link the user gave is followed anywhere. Nothing is opened, so a FIFO cannot hang the caller."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise error(f"{what} {path} not found") from None
    except OSError as e:
        raise error(f"{what} {path} cannot be read ({e.strerror})") from None
    target, via = path, ""
    if stat.S_ISLNK(st.st_mode):
        real = Path(os.path.realpath(path))
        if inside is not None:
            base = Path(os.path.realpath(inside))
            if not real.is_relative_to(base):
                raise error(f"{what} {path} is a symbolic link to {real}, outside {base}; not following it")
        target, via = real, f" (a symbolic link to {real})"
        try:
            st = os.stat(target)
        except OSError:
            raise error(f"{what} {path} is a dangling symbolic link") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{what} {path}{via} is {_kind(st.st_mode)}, not a regular file")
    if max_bytes is not None and st.st_size > max_bytes:
        raise error(f"{what} {path} has {st.st_size:,} bytes; {limit_name} is {max_bytes:,}")
    return target, st


def _open_checked(target: Path, path: Path, what: str, error: type[Exception]) -> int:
    """A read-only descriptor of a checked regular file that never blocks on open; ``error`` if it was
    swapped for something else between the check and the open."""
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(target, flags)
    except OSError as e:
        raise error(f"{what} {path} cannot be opened ({e.strerror})") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise error(f"{what} {path} is {_kind(st.st_mode)}, not a regular file")
    return fd


def read_head(path: Path, what: str, error: type[Exception], n: int = 4096) -> bytes:
    """The first ``n`` bytes of a file :func:`check_input_file` passed (for :func:`sniff`)."""
    fd = _open_checked(Path(path), Path(path), what, error)
    try:
        return os.read(fd, n)
    except OSError as e:
        raise error(f"{what} {path} cannot be read ({e.strerror})") from None
    finally:
        os.close(fd)


def read_bounded(
    path: Path, what: str, error: type[Exception], max_bytes: int, inside: Path | None = None
) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``; anything else raises ``error`` (one line).

    A symbolic link is followed only when it resolves to a file inside ``inside`` (default: the file's own
    directory). FIFOs, devices, sockets and directories are refused without being opened for reading, so a
    tampered directory can neither hang the reader nor make it read without end (:func:`check_input_file`).
    """
    path = Path(path)
    target, _ = check_input_file(path, what, error, max_bytes, inside if inside is not None else path.parent)
    fd = _open_checked(target, path, what, error)
    try:
        parts, total = [], 0
        while True:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not chunk:
                break
            parts.append(chunk)
            total += len(chunk)
            if total > max_bytes:
                raise error(f"{what} {path} has more than {max_bytes:,} bytes (the limit)")
    except OSError as e:
        raise error(f"{what} {path} cannot be read ({e.strerror})") from None
    finally:
        os.close(fd)
    return b"".join(parts)


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def _depth(doc: Any, limit: int) -> int:
    """Nesting depth of a parsed JSON document, without recursion (stops past ``limit``)."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, dict | list):
            deepest = max(deepest, d)
            if deepest > limit:
                return deepest
            children = node.values() if isinstance(node, dict) else node
            stack.extend((c, d + 1) for c in children if isinstance(c, dict | list))
    return deepest


def parse_json(data: bytes, what: str, error: type[Exception] = ModelFileError) -> Any:
    """JSON from bytes, refusing NaN/Infinity, nesting deeper than MAX_JSON_DEPTH and huge numbers."""
    try:
        doc = json.loads(data.decode("utf-8"), parse_constant=_no_constant)
    except RecursionError:
        raise error(f"{what} is nested too deeply (limit {MAX_JSON_DEPTH})") from None
    except (UnicodeDecodeError, ValueError) as e:  # JSONDecodeError, NaN, integers of > 4300 digits
        raise error(f"{what} is not valid JSON ({' '.join(str(e).split())})") from None
    if _depth(doc, MAX_JSON_DEPTH) > MAX_JSON_DEPTH:
        raise error(f"{what} is nested too deeply (limit {MAX_JSON_DEPTH})")
    return doc


def read_json(
    path: Path,
    what: str,
    error: type[Exception] = ModelFileError,
    max_bytes: int = MAX_JSON_BYTES,
    inside: Path | None = None,
) -> dict:
    """A JSON object from a regular file of bounded size (see :func:`read_bounded`); anything else raises
    ``error`` with a one-line message."""
    data = read_bounded(path, what, error, max_bytes, inside)
    doc = parse_json(data, f"{what} {path}", error)
    if not isinstance(doc, dict):
        raise error(f"{what} {path} does not hold a JSON object")
    return doc


# --------------------------------------------------------------------------------------------------------
# writing


def same_file(a: Path, b: Path) -> bool:
    """Whether two paths name the same file: equal after resolving links, or the same inode."""
    a, b = Path(a), Path(b)
    try:
        if a.resolve() == b.resolve():
            return True
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_not_input(
    out: Path, files: Sequence[Path] = (), dirs: Sequence[Path] = (), flag: str = "--out"
) -> None:
    """OutputError when ``out`` is one of the input ``files`` or lies in (or is) one of the input ``dirs``."""
    out = Path(out)
    for f in files:
        if same_file(out, f):
            raise OutputError(f"{flag} {out} is the input file {f}; write to another file")
    real = out.resolve()
    for d in dirs:
        base = Path(d).resolve()
        if real == base or real.is_relative_to(base) or same_file(out, d):
            raise OutputError(f"{flag} {out} is inside the input directory {d}; write somewhere else")


def check_writable(path: Path, flag: str = "--out") -> None:
    """OutputError (one line naming ``path``) unless ``path`` can be created: its nearest existing ancestor
    is a directory in which a file can be made (tried with a temporary file, removed at once). Asked before
    the work starts, so an unwritable output is found in a second, not after an hour of training."""
    path = Path(path)
    parent = path.absolute().parent
    while not os.path.lexists(parent) and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{flag} {path} cannot be created: {parent} is not a directory")
    try:
        fd, probe = tempfile.mkstemp(prefix=".mpen-probe.", dir=parent)
    except OSError as e:
        why = f"{parent} is not writable ({e.strerror})"
        raise OutputError(f"{flag} {path} cannot be written: {why}") from None
    os.close(fd)
    os.unlink(probe)


def check_output(path: Path, flag: str = "--out", overwrite: bool = False) -> None:
    """The rule for every output file of a command: never a directory, an existing file only with
    ``overwrite`` (a file carries no sign of having been written by mpen), and writable
    (:func:`check_writable`); OutputError with one line otherwise. Inputs are checked by
    :func:`check_not_input`, which ``overwrite`` does not lift."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        raise OutputError(f"{flag} {path} is a directory; give a file name")
    if os.path.lexists(path) and not overwrite:
        raise OutputError(f"{flag} {path} exists; not replacing it (add --overwrite to replace it)")
    check_writable(path, flag)


def write_atomically(
    path: Path, data: bytes | str, inputs: Sequence[Path] = (), overwrite: bool = True
) -> None:
    """Write a file through a temporary sibling and a rename, so a reader never sees half of it.

    ``inputs``: files that must not be replaced; checked again right before the rename. Without
    ``overwrite`` an existing ``path`` is never replaced, not even one that appeared while writing (the
    temporary file is linked into place, which fails when the name exists). Any OSError is an OutputError
    naming ``path`` (not the temporary file)."""
    path = Path(path)
    check_not_input(path, inputs, flag="output")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    except OSError as e:
        raise OutputError(f"{path} cannot be written ({e.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
        check_not_input(path, inputs, flag="output")
        if overwrite:
            os.replace(tmp, path)
        else:
            _link_into_place(Path(tmp), path)
    except FileExistsError:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"{path} appeared while writing; not replacing it (nothing written)") from None
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"{path} cannot be written ({e.strerror})") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _link_into_place(tmp: Path, path: Path) -> None:
    """Move ``tmp`` to ``path`` unless ``path`` exists (FileExistsError): a hard link never replaces; where
    the file system has none, a check right before the rename."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise
    except OSError as e:
        if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
            raise
        if os.path.lexists(path):
            raise FileExistsError(errno.EEXIST, "exists", str(path)) from None
        os.replace(tmp, path)
        return
    os.unlink(tmp)


def dir_problem(path: Path, marker: str, fmt: str, own: Collection[str]) -> str | None:
    """Why ``path`` may not be replaced by a new ``fmt`` directory, or None when it may: it is absent, an
    empty directory, or an ``fmt`` directory (``marker`` names its JSON file) holding only regular files
    named in ``own``. The reason is phrased to follow the path."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):  # absent (a parent that is a file: check_writable)
        return None
    if stat.S_ISLNK(st.st_mode):
        return "is a symbolic link; give the directory itself"
    if not stat.S_ISDIR(st.st_mode):
        return "exists and is not a directory"
    entries = list(os.scandir(path))
    if not entries:
        return None
    try:
        ok = read_json(path / marker, "marker", OutputError, inside=path).get("format") == fmt
    except OutputError:
        ok = False
    if not ok:
        return f"is a non-empty directory that is not an {fmt} directory"
    foreign = sorted(e.name for e in entries if e.name not in own or not e.is_file(follow_symlinks=False))
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        return f"holds files that are not part of an {fmt} directory ({shown})"
    return None


def write_dir_atomically(
    path: Path, write: Callable[[Path], None], problem: Callable[[Path], str | None] | None = None
) -> None:
    """Call ``write(tmp_dir)`` on a fresh sibling temporary directory, then move it to ``path``.

    ``problem(p)`` (e.g. :func:`dir_problem`; default: only an empty directory may be replaced) says why
    ``p`` may not be replaced; it is asked right before the rename, and again about what was moved aside,
    so a directory or file someone created at ``path`` meanwhile is never deleted (OutputError). An
    existing ``path`` is replaced only after the new content is complete; on any error nothing is left.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        write(tmp)
        _move_into_place(tmp, path, problem or absent_or_empty)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def absent_or_empty(path: Path) -> str | None:
    """None where ``path`` is absent or an empty directory (what :func:`write_dir_atomically` replaces by
    default), else why not; for a command's check of its output before it does any work."""
    if not os.path.lexists(path):
        return None
    if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
        return None
    return "exists"


def _refuse(path: Path, why: str) -> OutputError:
    return OutputError(f"{path} {why}; not replacing it (nothing written)")


def _move_into_place(tmp: Path, path: Path, problem: Callable[[Path], str | None]) -> None:
    why = problem(path)
    if why:
        raise _refuse(path, why)
    if not os.path.lexists(path):
        try:
            os.rename(tmp, path)  # fails if a file or a non-empty directory appeared since the check
        except OSError as e:
            if e.errno in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR):
                raise _refuse(path, "appeared while writing") from None
            raise
        return
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
    try:
        os.rename(path, old / "x")
        why = problem(old / "x")
        if why:  # changed between the check and the move: put it back untouched
            os.rename(old / "x", path)
            raise _refuse(path, why)
        try:
            os.rename(tmp, path)
        except BaseException:
            os.rename(old / "x", path)  # put the previous content back
            raise
    except BaseException:
        if not (old / "x").exists():
            shutil.rmtree(old, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)


def check_normalization(mean: Any, std: Any, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """A stored observation normalization as float64 arrays: ``dim`` means of at most MAX_MAGNITUDE in size
    and standard deviations in [MIN_STD, MAX_MAGNITUDE] (what a fit on data within the data limits gives);
    ValueError otherwise (a mean of 1e308 would overflow every observation)."""
    m, s = np.asarray(mean, np.float64), np.asarray(std, np.float64)
    if m.shape != (dim,) or s.shape != (dim,):
        raise ValueError(f"the normalization must hold {dim} means and {dim} stds")
    ok = np.all(np.abs(m) <= MAX_MAGNITUDE) and np.all((s >= MIN_STD) & (s <= MAX_MAGNITUDE))
    if not ok:  # NaN fails both comparisons
        raise ValueError(
            f"the normalization must be finite, its means at most {MAX_MAGNITUDE:g} in size and its stds in "
            f"[{MIN_STD:g}, {MAX_MAGNITUDE:g}]"
        )
    return m, s


def label_key(v: Any) -> Any:
    """A canonical, JSON-friendly action label: integral numbers as int, bools as bool, else str."""
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating) and np.isfinite(v) and float(v).is_integer():
        return int(v)
    return str(v)


def label_names(labels: Any) -> list[str]:
    """The action labels as the strings a command line names them by (:func:`label_key`'s canonical form)."""
    return [str(label_key(v)) for v in labels]
