"""The stage graph: pure stages, results cached by a hash of (parameters, upstream keys).

A stage's key is the SHA-256 of its name, the canonical JSON of the parameters it reads and the
keys of the stages it depends on, so an edit invalidates exactly the stages downstream of it.
Results live in memory for the session and, optionally, pickled on disk between runs.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..atomic import atomic_open

#: bump when a stage's output format or meaning changes, so old disk caches are ignored
CACHE_VERSION = 2
#: memory key prefix of an incremental stage's last result (not a content hash: never pickled)
_LAST = "last:"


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
    memory: dict[str, Any] = field(default_factory=dict)
    ran: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    on_start: Callable[[str], None] | None = None
    on_done: Callable[[str, float], None] | None = None
    _keys: dict[str, str] = field(default_factory=dict)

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
            return self._served(st, self.memory[k])
        disk = self._disk_path(name, k)
        if disk is not None and disk.exists():
            with open(disk, "rb") as fh:
                result = pickle.load(fh)
            self.memory[k] = result
            return self._served(st, result)
        inputs = [self.get(d) for d in st.deps]
        if self.on_start:
            self.on_start(name)
        t0 = time.perf_counter()
        if st.incremental:
            prev = self.memory.get(_LAST + name)
            result = st.run(st.params(self.recipe), *inputs, prev=prev)
            self.memory[_LAST + name] = result
        else:
            result = st.run(st.params(self.recipe), *inputs)
        dt = time.perf_counter() - t0
        self.ran.append(name)
        self.timings[name] = dt
        if self.on_done:
            self.on_done(name, dt)
        self.memory[k] = result
        if disk is not None:
            with atomic_open(disk) as fh:
                pickle.dump(result, fh, protocol=pickle.HIGHEST_PROTOCOL)
        return result

    def _served(self, st: Stage, result: Any) -> Any:
        if st.incremental:  # the next edit patches what the user last saw
            self.memory[_LAST + st.name] = result
        return result

    def with_recipe(self, recipe: Any) -> Graph:
        """The same graph and caches for an edited recipe (only changed stages will re-run)."""
        return Graph(
            self.stages, recipe, self.cache_dir, self.memory, [], {}, self.on_start, self.on_done
        )

    def _disk_path(self, name: str, key: str) -> Path | None:
        if self.cache_dir is None:
            return None
        return Path(self.cache_dir) / f"{name}-{key}.pkl"
