"""The run log, streamed to disk in chunks so that a run's memory does not grow with its length.

A run writes a folder (``runs/latest/log``) of *streams*, each a sequence of chunk files
``<stream>-<index:06d>.npz``, written atomically (temp file + rename), plus ``summary.json``. Every
``flush_seconds`` of simulated time (10 s) all streams go to disk and the summary is rewritten, so
a run that dies loses at most that much; one that ends or is interrupted flushes everything.
Memory: one chunk buffer per stream (10,000 physics steps ≈ 0.6 MB), whatever the run's length.

Streams (schema version 2; times are simulated seconds):
- ``steps`` (one record per physics step): time, com [3], velocity [3] (CoM, world), euler [3],
  contact [4] (executed plan), touching [4] (feet touching in the physics), command [3] (forward,
  lateral, yaw rate), pushing (a push is applied).
- ``mpc`` (one per MPC solve): time, cost (tracking cost P̃ of its optimal plan), status
  (``mpc_jax.admm.Status``), finite (forces and torques finite).
- ``plans`` (one per plan): time, seconds (wall), expansions, status (``mcts_jax.search.Status``),
  fallback (replaced by the last valid plan or a trot), finite (cost finite).
- ``roots`` (one per plan, the planner's input): time, state [12] (SRB), feet [4, 3] (world),
  contact [4], swing_time [4], stance_time [4] (the executed contact state and timers), command
  [3] (forward, lateral, yaw rate) and height (the commanded CoM height over the world origin,
  ground included): enough to rebuild the root (``roots_from_log``) and re-plan from it offline.
  Version-1 logs have no ``roots``; they read as empty.
- ``pushes`` (one per push): time (start).
- ``health`` (one per simulated second): time, rss_mb (resident memory now), max_rss_mb.
"""

from __future__ import annotations

import glob
import json
import os
import resource
import zipfile
from collections.abc import Iterator

import numpy as np

SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
FLUSH_SECONDS = 10.0

STREAMS: dict[str, dict[str, tuple[tuple[int, ...], type]]] = {
    "steps": {"time": ((), np.float64), "com": ((3,), np.float32),
              "velocity": ((3,), np.float32), "euler": ((3,), np.float32),
              "contact": ((4,), bool), "touching": ((4,), bool),
              "command": ((3,), np.float32), "pushing": ((), bool)},
    "mpc": {"time": ((), np.float64), "cost": ((), np.float32), "status": ((), np.int8),
            "finite": ((), bool)},
    "plans": {"time": ((), np.float64), "seconds": ((), np.float32),
              "expansions": ((), np.int32), "status": ((), np.int8), "fallback": ((), bool),
              "finite": ((), bool), "predicted_cost": ((), np.float32)},
    "roots": {"time": ((), np.float64), "state": ((12,), np.float32),
              "feet": ((4, 3), np.float32), "contact": ((4,), bool),
              "swing_time": ((4,), np.float32), "stance_time": ((4,), np.float32),
              "command": ((3,), np.float32), "height": ((), np.float32)},
    "pushes": {"time": ((), np.float64)},
    "health": {"time": ((), np.float64), "rss_mb": ((), np.float32),
               "max_rss_mb": ((), np.float32)},
}


class LogError(RuntimeError):
    """A log folder is missing, from another schema, or has a damaged chunk."""


def memory_mb() -> tuple[float, float]:
    """(resident memory now, peak resident memory) of this process [MB]."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0     # kB on Linux
    try:
        with open("/proc/self/statm") as f:
            now = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        now = peak
    return float(now), float(peak)


def _atomic_write(path: str, write) -> None:
    temp = f"{path}.tmp-{os.getpid()}"
    with open(temp, "wb") as f:
        write(f)
    os.replace(temp, path)


class _Stream:
    """Preallocated buffers of one stream; full buffers go to disk as one chunk."""

    def __init__(self, folder: str, name: str, size: int):
        self.folder, self.name, self.size = folder, name, size
        self.buffers = {field: np.zeros((size,) + shape, dtype)
                        for field, (shape, dtype) in STREAMS[name].items()}
        self.count = self.chunks = self.records = 0

    def append(self, values: dict) -> None:
        """Adds one record; a full buffer is written at once."""
        for field, buffer in self.buffers.items():
            buffer[self.count] = values[field]
        self.count += 1
        self.records += 1
        if self.count == self.size:
            self.flush()

    def flush(self) -> None:
        if self.count == 0:
            return
        path = os.path.join(self.folder, f"{self.name}-{self.chunks:06d}.npz")
        arrays = {field: buffer[:self.count] for field, buffer in self.buffers.items()}
        _atomic_write(path, lambda f: np.savez(f, **arrays))
        self.chunks += 1
        self.count = 0


class LogWriter:
    """Streams a run's records into ``folder`` (created; an old log there is removed).

    Args:
      folder: the log folder.
      timestep: the physics step [s] (sizes the ``steps`` buffer).
      flush_seconds: simulated time between flushes of every stream [s].
      capacity: records per buffer of the event streams (a full buffer is flushed early).

    Call :meth:`close` at the end, with the run's scalars (``fell``, ``interrupted``, …) for
    ``summary.json``.
    """

    def __init__(self, folder: str, timestep: float = 0.001,
                 flush_seconds: float = FLUSH_SECONDS, capacity: int = 4096):
        os.makedirs(folder, exist_ok=True)
        for old in glob.glob(os.path.join(folder, "*.npz")) + glob.glob(
                os.path.join(folder, "summary.json")):
            os.remove(old)
        self.folder, self.flush_seconds = folder, flush_seconds
        steps = max(1, int(round(flush_seconds / timestep))) + 1
        self.streams = {name: _Stream(folder, name, steps if name == "steps" else capacity)
                        for name in STREAMS}
        self.summary: dict = {"schema_version": SCHEMA_VERSION, "complete": False}
        self._next_flush = self._next_health = None
        self._write_summary()

    def step(self, **values) -> None:
        """One physics step's record (fields of the ``steps`` stream)."""
        now = float(values["time"])
        if self._next_flush is None:
            self._next_flush, self._next_health = now + self.flush_seconds, now
        if now >= self._next_flush - 1e-9:
            self.flush()
            self._next_flush += self.flush_seconds
        if now >= self._next_health - 1e-9:
            rss, peak = memory_mb()
            self.streams["health"].append({"time": now, "rss_mb": rss, "max_rss_mb": peak})
            self._next_health += 1.0
        self.streams["steps"].append(values)

    def event(self, stream: str, **values) -> None:
        """One record of an event stream (``mpc``, ``plans``, ``roots``, ``pushes``)."""
        self.streams[stream].append(values)

    def flush(self) -> None:
        """Writes every stream's buffered records and the summary."""
        for stream in self.streams.values():
            stream.flush()
        self._write_summary()

    def close(self, **summary) -> None:
        """Flushes every stream and writes the final summary (``complete: true``)."""
        self.summary.update(summary, complete=True)
        self.flush()

    def _write_summary(self) -> None:
        self.summary["records"] = {name: s.records for name, s in self.streams.items()}
        text = json.dumps(self.summary, indent=2).encode()
        _atomic_write(os.path.join(self.folder, "summary.json"), lambda f: f.write(text))


class LogReader:
    """Reads a log folder written by :class:`LogWriter`, chunk by chunk."""

    def __init__(self, folder: str):
        path = os.path.join(folder, "summary.json")
        if not os.path.isfile(path):
            raise LogError(f"no run log in {folder} (summary.json is missing)")
        try:
            with open(path) as f:
                self.summary = json.load(f)
        except (OSError, ValueError) as err:
            raise LogError(f"{path} is damaged: {err}") from err
        version = self.summary.get("schema_version")
        if version not in READABLE_VERSIONS:
            raise LogError(f"{folder}: log schema version {version}, this reader reads "
                           f"{', '.join(map(str, READABLE_VERSIONS))}")
        self.folder = folder
        self._index: dict[str, list] = {}

    def chunk_paths(self, stream: str) -> list[str]:
        return sorted(glob.glob(os.path.join(self.folder, f"{stream}-[0-9]*.npz")))

    def chunks(self, stream: str) -> Iterator[dict[str, np.ndarray]]:
        """The stream's chunks in order, each a dict of arrays."""
        for path in self.chunk_paths(stream):
            yield _load(path, stream)

    def index(self, stream: str) -> list[tuple[str, int, float, float]]:
        """(path, first record, first time, last time) of each chunk (read once, then cached)."""
        if stream not in self._index:
            rows, offset = [], 0
            for path in self.chunk_paths(stream):
                times = _load(path, stream, ("time",))["time"]
                if len(times):
                    rows.append((path, offset, float(times[0]), float(times[-1])))
                offset += len(times)
            self._index[stream] = rows
        return self._index[stream]

    def read(self, stream: str, start: float = -np.inf, end: float = np.inf,
             stride: int = 1) -> dict[str, np.ndarray]:
        """The stream's records with start ≤ time < end (every ``stride``-th record of the
        stream), concatenated; only the chunks that overlap [start, end) are read."""
        parts = {field: [] for field in STREAMS[stream]}
        for path, offset, first, last in self.index(stream):
            if last < start or first >= end:
                continue
            chunk = _load(path, stream)
            times = chunk["time"]
            keep = (times >= start) & (times < end)
            keep &= (np.arange(offset, offset + len(times)) % stride) == 0
            if keep.any():
                for field in parts:
                    parts[field].append(chunk[field][keep])
        return {field: np.concatenate(values) if values else
                np.zeros((0,) + STREAMS[stream][field][0], STREAMS[stream][field][1])
                for field, values in parts.items()}

    def first_and_last(self, stream: str) -> tuple[dict, dict] | None:
        """The first and the last record of a stream (None if it is empty)."""
        paths = self.chunk_paths(stream)
        if not paths:
            return None
        first, last = _load(paths[0], stream), _load(paths[-1], stream)
        pick = lambda chunk, i: {k: v[i] for k, v in chunk.items()}  # noqa: E731
        return pick(first, 0), pick(last, -1)


def _load(path: str, stream: str, fields=None) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as data:
            return {field: data[field] for field in fields or STREAMS[stream]}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise LogError(f"damaged log chunk {path}: {err}") from err
