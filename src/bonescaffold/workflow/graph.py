"""The stage graph: pure stages, results cached by a hash of (parameters, upstream keys).

A stage's key is the SHA-256 of its name, the canonical JSON of the parameters it reads and the
keys of the stages it depends on, so an edit invalidates exactly the stages downstream of it.
Results live in memory for the session and, optionally, pickled on disk between runs.

A disk entry is ``MAGIC + pickle + length + SHA-256(pickle)``, written atomically. One that is
truncated, corrupted or no longer unpickles (a run killed mid-write, a full disk, a changed
class) is a miss: it is deleted and the stage recomputed. Temporaries of killed writes are
swept when the graph first touches the folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import pickle
import struct
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..atomic import DiskFullError, atomic_open, remove_stale
from ..errors import BonescaffoldError

#: bump when a stage's output format or meaning changes, so old disk caches are ignored
CACHE_VERSION = 7
#: a disk entry: this, the pickle, then :data:`CACHE_TRAILER`
CACHE_MAGIC = b"bonescaffold-cache\x00"
#: the end of a disk entry: the pickle's length in bytes (little-endian uint64) and its
#: SHA-256 digest (32 bytes); an entry whose trailer does not match its pickle is a miss
#: (and is deleted)
CACHE_TRAILER = struct.Struct("<Q32s")
#: share of the machine's RAM the in-memory results may hold before old ones are dropped,
MEMORY_SHARE = 0.4
#: and at most this much: beyond the current recipe's results that is ~4 two-body edits at
#: 0.2 mm to go back to, and a budget that is reached soon makes the results an edit drops
#: the memory the next edit reuses, pages already mapped (see runtime.prefault)
SESSION_CACHE_BYTES = 2 * 2**30


def result_nbytes(obj: Any, _seen: set[int] | None = None) -> int:
    """Bytes of the NumPy arrays reachable from a stage result (each array counted once)."""
    seen = set() if _seen is None else _seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if hasattr(obj, "nbytes") and hasattr(obj, "dtype"):
        return int(obj.nbytes)
    if isinstance(obj, dict):
        return sum(result_nbytes(v, seen) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(result_nbytes(v, seen) for v in obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return sum(result_nbytes(getattr(obj, f.name, None), seen) for f in dataclasses.fields(obj))
    if hasattr(obj, "__dict__"):
        return sum(result_nbytes(v, seen) for v in vars(obj).values())
    return 0


class ResultCache(OrderedDict):
    """In-memory stage results by key, least recently used first, within a byte budget.

    A session of edits at 0.2 mm produces gigabytes of grids; when the budget is exceeded the
    least recently used results that the current recipe does not use are dropped (they are
    recomputed, or read from the disk cache, if an edit comes back to them).
    """

    def __init__(self, budget_bytes: int | None = None) -> None:
        super().__init__()
        if budget_bytes is None:
            import psutil

            env = os.environ.get("BONESCAFFOLD_CACHE_MB")
            total = psutil.virtual_memory().total
            budget_bytes = (
                int(float(env) * 2**20)
                if env
                else int(min(MEMORY_SHARE * total, SESSION_CACHE_BYTES))
            )
        self.budget = budget_bytes
        self.sizes: dict[str, int] = {}

    @property
    def nbytes(self) -> int:
        return sum(self.sizes.values())

    def touch(self, key: str) -> Any:
        self.move_to_end(key)
        return self[key]

    def put(self, key: str, value: Any, keep: set[str]) -> None:
        self[key] = value
        self.sizes[key] = result_nbytes(value)
        total = self.nbytes
        for old in list(self.keys()):
            if total <= self.budget:
                break
            if old in keep or old == key:
                continue
            total -= self.sizes.pop(old)
            del self[old]


@dataclass(frozen=True)
class Stage:
    """One step: ``run(params, *upstream_results) -> result``; ``params(recipe) -> JSON-able``.

    An ``incremental`` stage is also handed ``prev=``, its result for the recipe it last ran
    or was served for (or None), so it can patch that result where the edit reaches instead of
    starting over. It must return exactly what a run from scratch would return.
    """

    name: str
    deps: tuple[str, ...]
    params: Callable[[Any], Any]
    run: Callable[..., Any]
    incremental: bool = False
    #: what a refusal of this stage is about, for its message: the body and step (e.g.
    #: "body a, flange 0") and the recipe key its parameters come from (e.g. "flange.0")
    where: str = ""
    key: str = ""


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(o: Any) -> Any:
    if hasattr(o, "model_dump"):
        return o.model_dump(mode="json")
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON-able in a stage key: {type(o).__name__}")


@dataclass
class Graph:
    """Evaluates stages lazily with memoisation (see module docstring)."""

    stages: dict[str, Stage]
    recipe: Any
    cache_dir: Path | None = None
    memory: ResultCache = field(default_factory=ResultCache)
    ran: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    on_start: Callable[[str], None] | None = None
    on_done: Callable[[str, float], None] | None = None
    _keys: dict[str, str] = field(default_factory=dict)
    last: dict[str, Any] = field(default_factory=dict)  # incremental stages' last results
    _swept: bool = False  # the cache folder's stale temporaries removed

    def key(self, name: str) -> str:
        if name not in self._keys:
            st = self.stages[name]
            payload = canonical_json(
                {
                    "v": CACHE_VERSION,
                    "stage": name,
                    "params": st.params(self.recipe),
                    "deps": [self.key(d) for d in st.deps],
                }
            )
            self._keys[name] = hashlib.sha256(payload.encode()).hexdigest()[:32]
        return self._keys[name]

    def get(self, name: str) -> Any:
        k = self.key(name)
        st = self.stages[name]
        if k in self.memory:
            return self._served(st, self.memory.touch(k))
        disk = self._disk_path(name, k)
        if disk is not None:
            if not self._swept:
                remove_stale(disk.parent)  # what runs killed mid-write left
                self._swept = True
            found, result = self._read_disk(disk)
            if found:
                self.memory.put(k, result, set(self._keys.values()))
                return self._served(st, result)
        inputs = [self.get(d) for d in st.deps]
        if self.on_start:
            self.on_start(name)
        t0 = time.perf_counter()
        try:
            if st.incremental:
                prev = self.last.get(name)
                result = st.run(st.params(self.recipe), *inputs, prev=prev)
                self.last[name] = result
            else:
                result = st.run(st.params(self.recipe), *inputs)
        except BonescaffoldError as err:
            raise err.in_stage(st.where or f"stage {name}", st.key) from err
        dt = time.perf_counter() - t0
        self.ran.append(name)
        self.timings[name] = dt
        if self.on_done:
            self.on_done(name, dt)
        self.memory.put(k, result, set(self._keys.values()))
        self._touch_upstream(st)
        if disk is not None:
            self._write_disk(disk, result)
        return result

    def _read_disk(self, path: Path) -> tuple[bool, Any]:
        """``(True, result)`` from a whole, verified disk entry; ``(False, None)`` if there is
        none or it is damaged (then it is deleted, so that the stage's run replaces it)."""
        try:
            with open(path, "rb") as fh:
                n = os.fstat(fh.fileno()).st_size - len(CACHE_MAGIC) - CACHE_TRAILER.size
                if n < 0 or fh.read(len(CACHE_MAGIC)) != CACHE_MAGIC:
                    raise ValueError("not a cache entry")
                # verify before unpickling: a torn pickle can load as a wrong result
                sha, left = hashlib.sha256(), n
                while left:
                    chunk = fh.read(min(left, 1 << 20))
                    if not chunk:
                        raise ValueError("truncated")
                    sha.update(chunk)
                    left -= len(chunk)
                if CACHE_TRAILER.unpack(fh.read(CACHE_TRAILER.size)) != (n, sha.digest()):
                    raise ValueError("checksum mismatch")
                fh.seek(len(CACHE_MAGIC))
                return True, pickle.load(fh)
        except FileNotFoundError:
            return False, None
        except MemoryError:
            raise
        except OSError:
            return False, None  # unreadable now (not necessarily damaged): recompute
        except Exception:  # damaged, or pickled by code that has changed since
            with contextlib.suppress(OSError):
                path.unlink()
            return False, None

    def _write_disk(self, path: Path, result: Any) -> None:
        try:
            with atomic_open(path) as fh:
                fh.write(CACHE_MAGIC)
                hashed = _HashingWriter(fh)
                pickle.dump(result, hashed, protocol=pickle.HIGHEST_PROTOCOL)
                fh.write(CACHE_TRAILER.pack(hashed.nbytes, hashed.sha.digest()))
        except DiskFullError as err:
            folder = path.parent
            raise err.renamed(
                folder.parent,
                f"{folder.name}/{path.name} (stage cache)",
                hint=f"{err.hint}, or run without the stage cache (--no-cache)",
            ) from err.os_error

    def _served(self, st: Stage, result: Any) -> Any:
        """A cached result: it and the incremental stages it was built from become what the
        next edit patches (what the user last saw), as if they had just run."""
        if st.incremental:
            self.last[st.name] = result
        self._touch_upstream(st, mark_last=True)
        return result

    def _touch_upstream(self, st: Stage, *, mark_last: bool = False) -> None:
        """Touch the cached results ``st`` is built from, after it, so they are never older
        in the cache than a result built from them: the budget, which drops the oldest
        results first, then drops a result before the incremental results under it, and
        coming back to a recipe never finds its output cached but the results its next edit
        patches gone. ``mark_last``: also make those incremental results the last seen."""
        todo, seen = list(st.deps), set()
        while todo:
            name = todo.pop()
            if name in seen:
                continue
            seen.add(name)
            dep = self.stages[name]
            key = self.key(name)
            if key in self.memory:
                cached = self.memory.touch(key)
                if mark_last and dep.incremental:
                    self.last[name] = cached
            todo.extend(dep.deps)

    def with_recipe(self, recipe: Any) -> Graph:
        """The same graph and caches for an edited recipe (only changed stages will re-run)."""
        return Graph(
            self.stages, recipe, self.cache_dir, self.memory, [], {}, self.on_start,
            self.on_done, last=self.last, _swept=self._swept,
        )  # fmt: skip

    def _disk_path(self, name: str, key: str) -> Path | None:
        if self.cache_dir is None:
            return None
        return Path(self.cache_dir) / f"{name}-{key}.pkl"


class _HashingWriter:
    """A write-only file that hashes and counts what passes through it to ``fh``."""

    def __init__(self, fh: Any) -> None:
        self.fh = fh
        self.sha = hashlib.sha256()
        self.nbytes = 0

    def write(self, data: Any) -> int:
        view = memoryview(data)  # pickle hands over large array buffers as they are
        self.sha.update(view)
        self.nbytes += view.nbytes
        return self.fh.write(view)
