"""Plant logs on disk: CSV, Parquet or NPZ (by file extension) into :class:`Transitions`, and tables back out.

A file holds one row per time step in the row convention of :mod:`mpen.data.transitions`: the observation made
at time t, the action applied at t and the reward of that transition. Columns are named by the caller:

- observations: any number of numeric columns;
- action: one column of discrete labels (integers or strings), or one or more numeric columns of continuous
  actions (``action_type="auto"`` reads one integer or string column as labels, anything else as continuous);
- reward: one numeric column;
- episode (optional): an id per row; without it the whole file is one episode. The rows of an episode need
  not be contiguous: episodes are taken in the order they first appear, their rows in file order;
- time (optional): must increase strictly within every episode (or, with ``sort_by_time``, orders the rows);
- terminal (optional): true on a row whose transition ended in an absorbing failure (only an episode's last
  row). Without it no row is terminal, unless ``terminal_on_last`` marks the last row of every episode whose
  reward there is negative. An episode that just ends is a truncation.

Every problem is reported as a :class:`DataError` (a ``ValueError``) whose one-line message names the column
and the row. NPZ files are read with ``allow_pickle=False``: each 1-D array is a column, a 2-D array ``name``
gives the columns ``name_0``, ``name_1``, ...; complex or structured arrays are refused. Observations, rewards
and continuous actions must be finite and at most ``MAX_MAGNITUDE`` (1e15) in size. With
``action_type="auto"``, a number column of a few integer labels with a stray non-integer (0, 1, 2 and one 1.5)
is refused rather than read as continuous actions. A pandas DataFrame can be given instead of a path.
"""

from __future__ import annotations

import difflib
import hashlib
import io
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from mpen.data.transitions import Transitions
from mpen.deploy.files import check_input_file, label_key, read_head, sniff
from mpen.deploy.limits import MAX_ACTIONS, MAX_MAGNITUDE, READ_FACTOR, check_memory, memory_limit_bytes

FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".npz": "npz"}
TRUE_STRINGS = {"1", "true", "t", "yes", "y"}
FALSE_STRINGS = {"0", "false", "f", "no", "n", ""}
NEAR_DISCRETE_LABELS = 32  # auto: at most this many distinct values, nearly all integers, is a label column
NEAR_DISCRETE_SHARE = 0.9  # ... when at least this share of the rows holds an integer
Source = str | Path | pd.DataFrame
MAX_HEADER_BYTES = 16 * 2**20  # the first line of a CSV file (its column names)


class DataError(ValueError):
    """Input data that cannot be used, with a one-line message naming the file, column and row."""


class DataWarning(UserWarning):
    """Data that is used, but not all of it (e.g. skipped short episodes)."""


@dataclass(frozen=True)
class Columns:
    """Which columns of a file hold what (stored with a model, so later commands read files the same way)."""

    obs: tuple[str, ...]
    action: tuple[str, ...]
    reward: str
    episode: str | None = None
    time: str | None = None
    terminal: str | None = None
    terminal_on_last: bool = False  # without a terminal column: a negative reward on a last row is a failure
    sort_by_time: bool = False  # order each episode's rows by time instead of requiring them in order
    action_type: Literal["auto", "discrete", "continuous"] = "auto"

    def __post_init__(self) -> None:
        for what in ("obs", "action"):
            names = getattr(self, what)
            if isinstance(names, str) or not all(isinstance(c, str) for c in names):
                raise DataError(f"{what} must be a list of column names, got {names!r}")
            object.__setattr__(self, what, tuple(names))
        for what in ("episode", "time", "terminal"):
            if getattr(self, what) is not None and not isinstance(getattr(self, what), str):
                raise DataError(f"{what} must be a column name or None, got {getattr(self, what)!r}")
        if not isinstance(self.reward, str):
            raise DataError(f"reward must be a column name, got {self.reward!r}")
        for what in ("terminal_on_last", "sort_by_time"):
            if not isinstance(getattr(self, what), bool):
                raise DataError(f"{what} must be true or false, got {getattr(self, what)!r}")
        if not self.obs:
            raise DataError("name at least one observation column")
        if not self.action:
            raise DataError("name at least one action column")
        for what, names in (("observation", self.obs), ("action", self.action)):
            dup = sorted({c for c in names if list(names).count(c) > 1})
            if dup:
                raise DataError(f"{what} column {dup[0]!r} is named twice")
        self._check_roles()
        if self.action_type not in ("auto", "discrete", "continuous"):
            raise DataError(f"action type must be auto, discrete or continuous, got {self.action_type!r}")
        if self.action_type == "discrete" and len(self.action) > 1:
            raise DataError("discrete actions are one column of labels; several columns are continuous")
        if self.terminal is not None and self.terminal_on_last:
            raise DataError("give either a terminal column or terminal-on-last, not both")

    def _check_roles(self) -> None:
        """Every column has one role: an observation that is also the action, the reward (a target leak),
        the episode, time or terminal column is refused with its name."""
        seen: dict[str, str] = {}
        roles = [("an observation", c) for c in self.obs] + [("an action", c) for c in self.action]
        roles += [(f"the {k} column", getattr(self, k)) for k in ("reward", "episode", "time", "terminal")]
        for role, name in roles:
            if name is None:
                continue
            if name in seen:
                leak = (
                    " (a target leak: the model would read what it must predict)" if "reward" in role else ""
                )
                raise DataError(f"column {name!r} is both {seen[name]} and {role}{leak}; give it one role")
            seen[name] = role

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def describe(self) -> str:
        """One line: which column holds what (e.g. for 'the model's mapping')."""
        parts = [f"obs {','.join(self.obs)}", f"action {','.join(self.action)}", f"reward {self.reward}"]
        parts += [f"{k} {getattr(self, k) or '-'}" for k in ("episode", "time")]
        if self.terminal_on_last:
            parts.append("terminal: negative reward on a last row")
        else:
            parts.append(f"terminal {self.terminal or '-'}")
        if self.sort_by_time:
            parts.append("sorted by time")
        return "; ".join(parts)

    @classmethod
    def from_dict(cls, d: dict) -> Columns:
        if not isinstance(d, dict):
            raise ValueError("column settings must be a JSON object")
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown column settings {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True)
class Dataset:
    """Transitions read from a file, with what is needed to map them back to the file's rows and labels."""

    transitions: Transitions  # episodes 0..E-1 in the order they first appear in the file
    columns: Columns
    action_labels: list | None  # discrete: label of action index i as in the file; None for continuous
    rows: np.ndarray  # (N,) the file's row number (0-based, header not counted) of every transition row
    episode_ids: list  # (E,) the file's episode id of episode i (0 for a file without an episode column)
    times: np.ndarray | None  # (N,) the time column's values as in the file (None without a time column)
    path: str = ""
    fingerprint: str = ""  # sha256 of the table's content as read (tells the training file from others)

    @property
    def continuous(self) -> bool:
        return self.action_labels is None

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ids)

    def episode_lengths(self) -> np.ndarray:
        return np.bincount(self.transitions.episode, minlength=self.n_episodes)

    def select(self, keep: np.ndarray) -> Dataset:
        """The episodes whose indices are in ``keep`` (renumbered 0..), in their order."""
        keep = np.asarray(keep, dtype=np.int64)
        t = self.transitions
        rows = np.isin(t.episode, keep)
        remap = np.full(self.n_episodes, -1, np.int64)
        remap[keep] = np.arange(len(keep))
        sub = Transitions(
            t.obs[rows], t.action[rows], t.reward[rows], t.terminal[rows], remap[t.episode[rows]]
        )
        return replace(
            self,
            transitions=sub,
            rows=self.rows[rows],
            episode_ids=[self.episode_ids[i] for i in keep],
            times=None if self.times is None else self.times[rows],
        )

    def drop_short(self, min_length: int, warn: Callable[[str], None] | None = None) -> Dataset:
        """Skip episodes with fewer than ``min_length`` rows (with a warning); fail if none is left."""
        lengths = self.episode_lengths()
        short = np.flatnonzero(lengths < min_length)
        if len(short) == 0:
            return self
        if len(short) == self.n_episodes:
            raise DataError(
                f"{self._where()}every episode is shorter than {min_length} rows (the past window; longest "
                f"has {int(lengths.max())}); use a shorter past window or longer episodes"
            )
        ids = ", ".join(repr(self.episode_ids[i]) for i in short[:5]) + (", ..." if len(short) > 5 else "")
        (warn or _warn)(
            f"{self._where()}skipped {len(short)} of {self.n_episodes} episodes shorter than {min_length} "
            f"rows (the past window): {ids}"
        )
        return self.select(np.flatnonzero(lengths >= min_length))

    def _where(self) -> str:
        return f"{self.path}: " if self.path else ""


def _warn(message: str) -> None:
    warnings.warn(message, DataWarning, stacklevel=3)


# --------------------------------------------------------------------------------------------------------
# reading tables


def file_format(path: str | Path) -> str:
    """ "csv", "parquet" or "npz" from the file extension; DataError for anything else."""
    ext = Path(path).suffix.lower()
    if ext not in FORMATS:
        raise DataError(f"{path}: unknown file type {ext or '(none)'!r}; use .csv, .parquet or .npz")
    return FORMATS[ext]


def read_table(path: Source) -> pd.DataFrame:
    """A file as a DataFrame with string column names (no pickle is ever loaded); a DataFrame is copied with
    its column names made strings."""
    if isinstance(path, pd.DataFrame):
        df = path.copy(deep=False)
        df.columns = [str(c).strip() for c in df.columns]
        if len(df) == 0:
            raise DataError("the DataFrame has no rows")
        if len(set(df.columns)) != len(df.columns):
            raise DataError("the DataFrame has duplicate column names")
        return df.reset_index(drop=True)
    path = Path(path)
    fmt = file_format(path)
    check_data_file(path, fmt)
    try:
        if fmt == "csv":
            _unique(_csv_header(path), path)
            df = pd.read_csv(path, skipinitialspace=True, low_memory=False)
        elif fmt == "parquet":
            _check_parquet_size(path)
            df = pd.read_parquet(path)
        else:
            df = _read_npz(path)
    except DataError:
        raise
    except pd.errors.EmptyDataError:
        raise DataError(f"{path} is empty") from None
    except MemoryError:
        raise DataError(f"{path}: out of memory while reading it; use a smaller file") from None
    except Exception as e:  # pandas/pyarrow/zipfile raise many types for corrupt files
        raise DataError(f"{path} cannot be read as {fmt} ({_one_line(e)})") from None
    df.columns = [str(c).strip() for c in df.columns]
    _unique(list(df.columns), path)
    if len(df) == 0:
        raise DataError(f"{path} has no data rows")
    return df


EXPECTED_MAGIC = {"parquet": (b"PAR1", "a Parquet file"), "npz": (b"PK\x03\x04", "an NPZ (zip) archive")}


def check_data_file(path: Path, fmt: str) -> None:
    """Before a data file is parsed: a regular file (the shared check of every input file), small enough
    to parse within the memory limit (:data:`mpen.deploy.limits.READ_FACTOR` bytes per byte), and of the
    format
    its extension names by its first bytes (a gzip file named .csv, a CSV named .parquet); DataError with
    one line otherwise."""
    target, st = check_input_file(path, "data file", DataError)
    if st.st_size == 0:
        raise DataError(f"{path} is empty")
    factor = READ_FACTOR[fmt]
    limit = memory_limit_bytes()
    if st.st_size * factor > limit:
        raise DataError(
            f"{path} has {st.st_size:,} bytes; reading a {fmt} file that large would need about "
            f"{st.st_size * factor / 2**30:,.3g} GiB, more than the limit of {limit / 2**30:.3g} GiB "
            "(MPEN_MEMORY_LIMIT_GB); use a smaller file"
        )
    head = read_head(target, "data file", DataError)
    found = sniff(head)
    if fmt == "csv":
        if found is not None or b"\x00" in head:
            kind = found or "binary (it holds NUL bytes)"
            hint = "; decompress it first" if found and found.endswith("compressed") else ""
            raise DataError(f"{path} is {kind}, not a CSV text file{hint}")
        return
    magic, name = EXPECTED_MAGIC[fmt]
    if not head.startswith(magic):
        what = f"it is {found}" if found else f"its first bytes are {head[:8]!r}"
        raise DataError(f"{path} cannot be read as {fmt}: it is not {name} ({what})")


def _unique(names: Sequence[str], path: Path) -> None:
    """DataError naming a column that appears more than once (a second column of the same name would be
    read silently in place of the first, or renamed)."""
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise DataError(f"{path}: column {name!r} appears more than once; give every column its own name")
        seen.add(name)


def _csv_header(path: Path) -> list[str]:
    """The column names of a CSV file's first line (stripped), as written: pandas would rename duplicates."""
    import csv

    with open(path, "rb") as f:
        line = f.readline(MAX_HEADER_BYTES + 1)
    if len(line) > MAX_HEADER_BYTES:
        raise DataError(f"{path}: the header line is longer than {MAX_HEADER_BYTES:,} bytes")
    try:
        text = line.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise DataError(f"{path}: the header line is not UTF-8 text") from None
    rows = list(csv.reader([text]))
    return [c.strip() for c in rows[0]] if rows else []


def _check_parquet_size(path: Path) -> None:
    """The rows x columns a Parquet file's metadata announces, against the memory limit (its pages are
    compressed, so the file's size says little)."""
    import pyarrow.parquet as pq

    meta = pq.read_metadata(path)
    need = 8 * 4 * meta.num_rows * max(1, meta.num_columns)
    try:
        check_memory(
            need,
            f"reading {path} ({meta.num_rows:,} rows x {meta.num_columns:,} columns)",
            "use a smaller file",
        )
    except ValueError as e:
        raise DataError(str(e)) from None


def _check_npz_size(path: Path) -> None:
    """The uncompressed sizes an NPZ archive's directory announces, against the memory limit (a compressed
    archive of zeros is small on disk)."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        need = 2 * sum(i.file_size for i in z.infolist())
    try:
        check_memory(need, f"reading {path} (its arrays uncompressed)", "use a smaller file")
    except ValueError as e:
        raise DataError(str(e)) from None


def _read_npz(path: Path) -> pd.DataFrame:
    _check_npz_size(path)
    cols: dict[str, np.ndarray] = {}
    with np.load(path, allow_pickle=False) as z:
        for name in z.files:
            a = z[name]
            if a.dtype.kind not in "biufUSMm":
                kind = "complex numbers" if a.dtype.kind == "c" else "not numbers, strings or datetimes"
                raise DataError(f"{path}: array {name!r} has dtype {a.dtype} ({kind}); use real numbers")
            if a.ndim == 1:
                parts = {name: a}
            elif a.ndim == 2:
                parts = {f"{name}_{j}": a[:, j] for j in range(a.shape[1])}
            else:
                raise DataError(f"{path}: array {name!r} has shape {a.shape}; use 1-D or 2-D arrays")
            _unique([*cols, *parts], path)
            cols.update(parts)
    lengths = {len(v) for v in cols.values()}
    if len(lengths) > 1:
        raise DataError(f"{path}: arrays have different lengths {sorted(lengths)}")
    return pd.DataFrame(cols)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _show(v: Any) -> str:
    return repr(v.item() if isinstance(v, np.generic) else v)


def _row_ref(i: int, fmt: str) -> str:
    return f"row {i} (line {i + 2})" if fmt == "csv" else f"row {i}"


def _require(df: pd.DataFrame, name: str, what: str, path: str) -> pd.Series:
    if name in df.columns:
        return df[name]
    close = difflib.get_close_matches(name, list(df.columns), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    avail = list(df.columns)
    shown = ", ".join(avail[:40]) + (f", ... ({len(avail)} in all)" if len(avail) > 40 else "")
    raise DataError(f"{what} column {name!r} not found in {path}{hint} available columns: {shown}")


def fingerprint(df: pd.DataFrame) -> str:
    """sha256 of a table's column names and values (the same table read again gives the same value)."""
    h = hashlib.sha256("\x1f".join(map(str, df.columns)).encode())
    h.update(pd.util.hash_pandas_object(df, index=False).to_numpy().tobytes())
    return h.hexdigest()


def _numeric(s: pd.Series, name: str, path: str, fmt: str, limit: float | None = MAX_MAGNITUDE) -> np.ndarray:
    """A column as finite float64 (|value| <= ``limit``), or a DataError naming the first bad row."""
    if pd.api.types.is_bool_dtype(s):
        values = s.to_numpy(dtype=np.float64)
    elif pd.api.types.is_numeric_dtype(s):
        values = s.to_numpy(dtype=np.float64, na_value=np.nan)
    else:
        conv = pd.to_numeric(s, errors="coerce")
        bad = np.flatnonzero(conv.isna().to_numpy() & s.notna().to_numpy())
        if len(bad):
            i = int(bad[0])
            raise DataError(
                f"{path}: column {name!r} has a non-numeric value {_show(s.iloc[i])} at {_row_ref(i, fmt)}"
            )
        values = conv.to_numpy(dtype=np.float64, na_value=np.nan)
    nan = np.flatnonzero(np.isnan(values))
    if len(nan):
        raise DataError(f"{path}: column {name!r} has a missing or NaN value at {_row_ref(int(nan[0]), fmt)}")
    inf = np.flatnonzero(np.isinf(values))
    if len(inf):
        raise DataError(f"{path}: column {name!r} has an infinite value at {_row_ref(int(inf[0]), fmt)}")
    if limit is not None:
        big = np.flatnonzero(np.abs(values) > limit)
        if len(big):
            i = int(big[0])
            raise DataError(
                f"{path}: column {name!r} has {values[i]:g} at {_row_ref(i, fmt)}, beyond the limit of "
                f"{limit:g} in size; rescale the column"
            )
    return values


def _no_missing(s: pd.Series, name: str, path: str, fmt: str) -> None:
    missing = np.flatnonzero(s.isna().to_numpy())
    if len(missing):
        raise DataError(f"{path}: column {name!r} has a missing value at {_row_ref(int(missing[0]), fmt)}")


def sort_labels(keys: Sequence) -> list:
    """Numbers in numeric order, then strings in lexical order (the action index order of a model)."""
    nums = sorted(k for k in keys if not isinstance(k, str))
    return nums + sorted(k for k in keys if isinstance(k, str))


def _integral(s: pd.Series) -> bool:
    if pd.api.types.is_integer_dtype(s) or pd.api.types.is_bool_dtype(s):
        return True
    if pd.api.types.is_float_dtype(s):
        v = s.to_numpy(dtype=np.float64, na_value=np.nan)
        return bool(np.all(np.isfinite(v) & (v == np.round(v))))
    return False


def _discrete_actions(
    s: pd.Series, name: str, path: str, fmt: str, labels: Sequence | None
) -> tuple[np.ndarray, list]:
    """Label indices (N,) and the labels; with ``labels`` (a model's) given, every value must be one."""
    _no_missing(s, name, path, fmt)
    if pd.api.types.is_numeric_dtype(s) and not _integral(s):
        bad = np.flatnonzero(s.to_numpy(np.float64) != np.round(s.to_numpy(np.float64)))
        i = int(bad[0])
        raise DataError(
            f"{path}: discrete action column {name!r} has {_show(s.iloc[i])} at {_row_ref(i, fmt)}; labels "
            "must be integers or strings (use continuous actions for real values)"
        )
    codes, uniques = pd.factorize(s, sort=False)
    keys = [label_key(u) for u in uniques]
    if labels is None:
        if len(keys) > MAX_ACTIONS:
            raise DataError(
                f"{path}: discrete action column {name!r} has {len(keys):,} labels; the limit is "
                f"{MAX_ACTIONS:,} (use continuous actions for real values)"
            )
        labels_out = sort_labels(keys)
        index_of = {k: i for i, k in enumerate(labels_out)}
        return np.array([index_of[k] for k in keys], np.int64)[codes], labels_out
    labels_out = [label_key(v) for v in labels]
    lookup = {k: i for i, k in enumerate(labels_out)}
    by_str = {str(k): i for i, k in enumerate(labels_out)}
    mapped = []
    for j, k in enumerate(keys):
        idx = lookup.get(k, by_str.get(str(k)))
        if idx is None:
            i = int(np.flatnonzero(codes == j)[0])
            known = ", ".join(repr(v) for v in labels_out)
            raise DataError(
                f"{path}: action label {k!r} at {_row_ref(i, fmt)} was not in the model's training data "
                f"(known labels: {known})"
            )
        mapped.append(idx)
    return np.asarray(mapped, np.int64)[codes], labels_out


def _boolean(s: pd.Series, name: str, path: str, fmt: str) -> np.ndarray:
    _no_missing(s, name, path, fmt)
    if pd.api.types.is_bool_dtype(s):
        return s.to_numpy(dtype=bool)
    if pd.api.types.is_numeric_dtype(s):
        v = s.to_numpy(dtype=np.float64)
        bad = np.flatnonzero((v != 0) & (v != 1))
    else:
        low = s.astype(str).str.strip().str.lower()
        v = low.isin(TRUE_STRINGS).to_numpy()
        bad = np.flatnonzero(~(low.isin(TRUE_STRINGS) | low.isin(FALSE_STRINGS)).to_numpy())
    if len(bad):
        i = int(bad[0])
        raise DataError(
            f"{path}: terminal column {name!r} has {_show(s.iloc[i])} at {_row_ref(i, fmt)}; "
            "use true/false or 1/0"
        )
    return np.asarray(v, dtype=bool)


def _time_values(s: pd.Series, name: str, path: str, fmt: str) -> np.ndarray:
    """The time column as float64 (datetimes as nanoseconds)."""
    if pd.api.types.is_datetime64_any_dtype(s):
        _no_missing(s, name, path, fmt)
        return s.astype("int64").to_numpy(np.float64)
    if not pd.api.types.is_numeric_dtype(s) and pd.to_numeric(s, errors="coerce").isna().any():
        parsed = pd.to_datetime(s, errors="coerce", format="ISO8601")
        if not parsed.isna().any():
            return parsed.astype("int64").to_numpy(np.float64)
    return _numeric(s, name, path, fmt, limit=None)


def _check_not_near_discrete(s: pd.Series, name: str, path: str, fmt: str) -> None:
    """A float column of a few values, nearly all integers: a typo among labels, not continuous actions."""
    v = s.to_numpy(dtype=np.float64, na_value=np.nan)
    finite = np.isfinite(v)
    if not finite.any():
        return
    integral = finite & (v == np.round(v))
    values = np.unique(v[finite])
    share = integral.sum() / finite.sum()
    if len(values) <= NEAR_DISCRETE_LABELS and share >= NEAR_DISCRETE_SHARE and not integral[finite].all():
        i = int(np.flatnonzero(finite & ~integral)[0])
        shown = ", ".join(f"{x:g}" for x in values[values == np.round(values)][:8])
        raise DataError(
            f"{path}: action column {name!r} looks like labels ({shown}) but has {_show(s.iloc[i])} at "
            f"{_row_ref(i, fmt)}; fix that value, or pass --action-type continuous"
        )


# --------------------------------------------------------------------------------------------------------
# files to Dataset


def read_dataset(
    path: Source,
    columns: Columns,
    action_labels: Sequence | None = None,
    continuous: bool | None = None,
    name: str | None = None,
) -> Dataset:
    """Read and validate a file (or a DataFrame) into a :class:`Dataset` (see the module docstring).

    ``action_labels`` (a trained model's) fixes the label order and refuses unknown labels; ``continuous``
    (a trained model's action kind) overrides ``columns.action_type``. ``name``: the file a DataFrame was
    read from, for messages (CSV line numbers are given when it ends in .csv).
    """
    if isinstance(path, pd.DataFrame):
        path_s = name or "DataFrame"
        fmt = FORMATS.get(Path(name).suffix.lower(), "frame") if name else "frame"
    else:
        path_s = str(path)
        fmt = file_format(path)
    df = read_table(path)
    obs_cols = [_require(df, c, "observation", path_s) for c in columns.obs]
    act_cols = [_require(df, c, "action", path_s) for c in columns.action]
    rew_col = _require(df, columns.reward, "reward", path_s)
    ep_col = _require(df, columns.episode, "episode", path_s) if columns.episode else None
    time_col = _require(df, columns.time, "time", path_s) if columns.time else None
    term_col = _require(df, columns.terminal, "terminal", path_s) if columns.terminal else None

    obs = np.stack([_numeric(s, c, path_s, fmt) for s, c in zip(obs_cols, columns.obs, strict=True)], axis=1)
    reward = _numeric(rew_col, columns.reward, path_s, fmt)

    action, labels = _actions(act_cols, columns, path_s, fmt, continuous, action_labels)
    order, codes, episode_ids = _episode_order(ep_col, time_col, columns, len(df), path_s, fmt)
    terminal = _terminals(term_col, columns, codes, order, episode_ids, reward, path_s, fmt)
    try:
        trans = Transitions(obs[order], action[order], reward[order], terminal, codes.astype(np.int64))
    except ValueError as e:  # the checks above should leave nothing for this
        raise DataError(f"{path_s}: {_one_line(e)}") from None
    return Dataset(
        transitions=trans,
        columns=columns,
        action_labels=labels,
        rows=order.astype(np.int64),
        episode_ids=episode_ids,
        times=None if time_col is None else time_col.to_numpy()[order],
        path=path_s if not isinstance(path, pd.DataFrame) or name else "",
        fingerprint=fingerprint(df),
    )


def _actions(
    act_cols: list[pd.Series],
    columns: Columns,
    path_s: str,
    fmt: str,
    continuous: bool | None,
    action_labels: Sequence | None,
) -> tuple[np.ndarray, list | None]:
    """The action rows (continuous vectors, or discrete label indices) and the labels (None: continuous)."""
    if continuous is None:
        one = act_cols[0]
        if columns.action_type == "auto" and len(act_cols) == 1 and pd.api.types.is_float_dtype(one):
            _check_not_near_discrete(one, columns.action[0], path_s, fmt)
        continuous = columns.action_type == "continuous" or (
            columns.action_type == "auto"
            and (len(act_cols) > 1 or (pd.api.types.is_float_dtype(one) and not _integral(one)))
        )
    elif not continuous and len(act_cols) != 1:
        raise DataError(f"this model takes one discrete action column, got {len(act_cols)}")
    if continuous:
        action = np.stack(
            [_numeric(s, c, path_s, fmt) for s, c in zip(act_cols, columns.action, strict=True)], 1
        )
        return action, None
    action, labels = _discrete_actions(act_cols[0], columns.action[0], path_s, fmt, action_labels)
    if len(labels) < 2 and action_labels is None:
        raise DataError(f"{path_s}: action column {columns.action[0]!r} holds a single label {labels[0]!r}")
    return action, labels


def _episode_order(
    ep_col: pd.Series | None, time_col: pd.Series | None, columns: Columns, n: int, path_s: str, fmt: str
) -> tuple[np.ndarray, np.ndarray, list]:
    """The rows in episode (and, with a time column, time) order, each row's episode code in that order,
    and the episodes' ids."""
    if ep_col is not None:
        _no_missing(ep_col, columns.episode, path_s, fmt)
        codes, uniques = pd.factorize(ep_col, sort=False)
        episode_ids = [label_key(u) for u in uniques]
    else:
        codes, episode_ids = np.zeros(n, np.int64), [0]
    times = _time_values(time_col, columns.time, path_s, fmt) if time_col is not None else None
    if times is not None and columns.sort_by_time:
        order = np.lexsort((times, codes))
    else:
        order = np.argsort(codes, kind="stable")
    codes = codes[order]
    if times is not None:
        _check_times(times[order], codes, order, episode_ids, columns.time, path_s, fmt)
    return order, codes, episode_ids


def _terminals(
    term_col: pd.Series | None,
    columns: Columns,
    codes: np.ndarray,
    order: np.ndarray,
    episode_ids: list,
    reward: np.ndarray,
    path_s: str,
    fmt: str,
) -> np.ndarray:
    """The terminal flags in episode order: the named column (only an episode's last row may be true), or
    with ``terminal_on_last`` an episode's last row when its reward is negative, else none."""
    n = len(codes)
    starts = np.r_[0, np.flatnonzero(codes[1:] != codes[:-1]) + 1]
    last = np.zeros(n, bool)
    last[np.r_[starts[1:], n] - 1] = True
    if term_col is not None:
        terminal = _boolean(term_col, columns.terminal, path_s, fmt)[order]
        bad = np.flatnonzero(terminal & ~last)
        if len(bad):
            i = int(order[bad[0]])
            raise DataError(
                f"{path_s}: terminal {_row_ref(i, fmt)} is not the last row of episode "
                f"{episode_ids[codes[bad[0]]]!r}; a failure must end its episode"
            )
    elif columns.terminal_on_last:
        terminal = last & (reward[order] < 0)
    else:
        terminal = np.zeros(n, bool)
    return terminal


def _check_times(
    t: np.ndarray, codes: np.ndarray, order: np.ndarray, ids: list, name: str, path: str, fmt: str
) -> None:
    same = codes[1:] == codes[:-1]
    dt = np.diff(t)
    dup = np.flatnonzero(same & (dt == 0))
    back = np.flatnonzero(same & (dt < 0))
    if len(dup) and (not len(back) or dup[0] < back[0]):
        j = int(dup[0])
        raise DataError(
            f"{path}: duplicate time {t[j + 1]:g} in column {name!r} of episode {ids[codes[j]]!r} "
            f"({_row_ref(int(order[j]), fmt)} and {_row_ref(int(order[j + 1]), fmt)})"
        )
    if len(back):
        j = int(back[0])
        raise DataError(
            f"{path}: time column {name!r} is not increasing in episode {ids[codes[j]]!r}: "
            f"{t[j + 1]:g} after {t[j]:g} at {_row_ref(int(order[j + 1]), fmt)} "
            "(sort the file, or use --sort-by-time to order each episode's rows by time)"
        )


# --------------------------------------------------------------------------------------------------------
# writing tables


def table_bytes(df: pd.DataFrame, fmt: str) -> bytes:
    """A DataFrame serialized as "csv", "parquet" or "npz" (one 1-D array per column, no pickle)."""
    if fmt == "csv":
        return df.to_csv(index=False).encode()
    buf = io.BytesIO()
    if fmt == "parquet":
        df.to_parquet(buf, index=False)
    else:
        arrays = {}
        for c in df.columns:
            col = df[c]
            arrays[str(c)] = (
                col.to_numpy() if pd.api.types.is_numeric_dtype(col) else col.astype(str).to_numpy(str)
            )
        np.savez(buf, **arrays)
    return buf.getvalue()


def write_table(
    path: str | Path, df: pd.DataFrame, inputs: Sequence[str | Path] = (), overwrite: bool = True
) -> None:
    """Write a table by file extension through a temporary file and a rename (never half a file); never
    over one of the ``inputs`` (checked again right before the rename), nor, without ``overwrite``, over
    any existing file."""
    from mpen.deploy.files import write_atomically

    data = table_bytes(df, file_format(path))
    write_atomically(Path(path), data, [Path(p) for p in inputs], overwrite=overwrite)
