"""Result directories: refuse to overwrite earlier results, write atomically."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

RESULT_FILES = ("episodes.parquet", "summary.json", "summary.md", "run.json")


class OutputExistsError(FileExistsError):
    pass


def check_out_dir(
    out: str | os.PathLike[str], overwrite: bool, result_files: Iterable[str] = RESULT_FILES
) -> Path:
    """Raise before any work if ``out`` holds earlier results and ``overwrite`` is False."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"--out {str(path)!r} is a file; pass a directory.")
    existing = [name for name in result_files if (path / name).exists()]
    if existing and not overwrite:
        raise OutputExistsError(
            f"--out {str(path)!r} already holds results ({', '.join(existing)}); pass --overwrite "
            "to replace them, or choose another directory."
        )
    parent = path.parent if not path.exists() else path
    if not os.access(parent if parent.exists() else Path.cwd(), os.W_OK):
        raise OutputExistsError(f"--out {str(path)!r} is not writable.")
    return path


def atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, data: Any) -> None:
    def w(tmp: str) -> None:
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=2, sort_keys=False, default=_json_default)
            fh.write("\n")

    atomic_write(path, w)


def write_text(path: Path, text: str) -> None:
    def w(tmp: str) -> None:
        with open(tmp, "w") as fh:
            fh.write(text)

    atomic_write(path, w)


def write_parquet(path: Path, records: list[dict[str, Any]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(records)
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def read_parquet_records(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def read_partial_jobs(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Job key -> records of an interrupted evaluation (one JSON line per finished job); a torn last
    line (a crash mid-write) is dropped, so that job runs again."""
    done: dict[str, list[dict[str, Any]]] = {}
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        done[entry["job"]] = entry["records"]
    return done


def append_partial_job(path: Path, key: str, records: list[dict[str, Any]]) -> None:
    """Add one finished job's records to ``path`` and flush it to disk."""
    with path.open("a") as f:
        f.write(json.dumps({"job": key, "records": records}, default=_json_value) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _json_value(value: Any) -> Any:
    return value.item() if hasattr(value, "item") else str(value)
