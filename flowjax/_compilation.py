"""Compiled programs kept on disk, in a per-user folder: a second run of a scene of the
same structure loads its programs instead of compiling (or even tracing) them again.

Two tiers. JAX's persistent compilation cache skips XLA's compiler for any program, but
JAX still traces and lowers the program to find it (2-3 s for a fit's step). For the few
programs that matter most (a fit's step), `load_program` finds the compiled executable
by the structure of its arguments instead, so that nothing is traced.
"""

import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import re
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.experimental.compilation_cache import compilation_cache

# Programs faster to compile than this are not worth a file (most of a scene's small
# conversions take 10-30 ms); a fit step takes seconds.
MIN_COMPILE_SECONDS = 0.1
# The least recently used programs are removed beyond this size.
MAX_BYTES = 1 << 30
MAX_PROGRAM_BYTES = 1 << 29
ENV = "FLOWJAX_CACHE_DIR"
_PROGRAM_FORMAT = 1
# The folder of `enable_compilation_cache`, if it was called: JAX's cache is kept in
# `<folder>/jax`, the stored programs in `<folder>/programs`.
_FOLDER: list[Path | None] = [None]
_OFF = ("", "0", "off", "none", "false", "no")


def default_cache_dir() -> Path | None:
    """Where [`flowjax.enable_compilation_cache`][] keeps compiled programs by default.

    `$FLOWJAX_CACHE_DIR` if set (`off`, `0` or an empty value: no cache), else
    `$XDG_CACHE_HOME/flowjax`, else `~/.cache/flowjax`.
    """
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "flowjax"


def enable_compilation_cache(
    path: str | os.PathLike | None = None, *, max_bytes: int = MAX_BYTES
) -> Path | None:
    """Keep the programs JAX compiles in a folder on disk, so that the next process
    that needs the same program (a second `flowjax fit`, `render` or `edit` of a scene
    with the same structure) loads it instead of compiling it.

    The command line calls this at start; a notebook or script may call it before its
    first jitted call. It sets JAX's process-wide `jax_compilation_cache_dir` option.

    **Arguments:**

    - `path`: the folder (JAX's cache goes in `jax/` inside it, the programs found
      without tracing in `programs/`); by default [`flowjax.default_cache_dir`][]
      (from `$FLOWJAX_CACHE_DIR`, which also turns the cache off with `off`).
    - `max_bytes`: beyond this size, the least recently used programs are removed.

    **Returns:** the folder, or `None` when the cache is off or the folder cannot be
    created (then every program is compiled, as without a cache).

    Programs with host callbacks are never stored by JAX; the fit's step programs are
    built without them.
    """
    folder = default_cache_dir() if path is None else Path(path).expanduser()
    if folder is None:
        return None
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        (folder / "jax").mkdir(mode=0o700, exist_ok=True)
    except OSError:
        return None
    if not os.access(folder / "jax", os.W_OK):
        return None
    compilation_cache.reset_cache()  # a cache JAX already set up (or declined) is redone
    jax.config.update("jax_compilation_cache_dir", str(folder / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:
        import filelock  # noqa: F401  # the size limit locks the folder while it evicts

        jax.config.update("jax_compilation_cache_max_size", int(max_bytes))
    except ImportError:
        pass
    _FOLDER[0] = folder
    return folder


def _programs() -> Path | None:
    folder = _FOLDER[0]
    # Off again if the JAX cache was since moved or turned off.
    if folder is None or jax.config.jax_compilation_cache_dir != str(folder / "jax"):
        return None
    # The stored programs are machine code that is loaded and run: only from a folder
    # that no one else can write to.
    try:
        st = folder.stat()
    except OSError:
        return None
    if st.st_uid != os.getuid() or st.st_mode & 0o022:
        return None
    return folder / "programs"


# -- programs found by the structure of their arguments -----------------------------------

# Text that names an object by where it sits in one process's memory, or a function that
# cannot be told from another of the same name: a key holding it could match another
# object, so no program is stored for it. "..." is a long array's repr cut short.
_UNSTABLE = re.compile(r" at 0x[0-9a-fA-F]+|<lambda>|<locals>|\.\.\.")


@functools.cache
def _environment() -> bytes:
    # Everything besides the arguments that decides what a program computes: the
    # versions of the libraries that trace it, flowjax's own source (an edited checkout
    # keeps its version number) and the devices.
    h = hashlib.sha256()
    for name in ("jax", "jaxlib", "equinox", "optimistix", "lineax"):
        try:
            h.update(f"{name}={importlib.metadata.version(name)};".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{name}=?;".encode())
    package = Path(__file__).parent
    for path in sorted(package.rglob("*.py")):
        h.update(str(path.relative_to(package)).encode())
        h.update(path.read_bytes())
    h.update(f"on_error={os.environ.get('EQX_ON_ERROR', 'raise')};".encode())
    h.update(";".join(f"{d.platform}:{d.device_kind}" for d in jax.devices()).encode())
    return h.digest()


def structure_key(*parts: Any) -> str | None:
    """A digest of what a program of `parts` is compiled from: their pytree structure,
    the values that are not arrays (static fields included) and the arrays' shapes and
    dtypes, with the environment (library versions, flowjax's source, x64, devices).

    `None` when a part holds something that could not be recognised in another process
    (a lambda, a local function, an object known only by its address).
    """
    h = hashlib.sha256(_environment())
    h.update(f"x64={jax.config.jax_enable_x64};".encode())  # may change within a process
    for part in parts:
        leaves, treedef = jax.tree.flatten(part)
        text = [str(treedef)]
        for leaf in leaves:
            if isinstance(leaf, jax.Array | np.ndarray | np.generic):
                weak = getattr(leaf, "weak_type", False)
                text.append(f"{np.dtype(leaf.dtype).str}{tuple(leaf.shape)}{'w' if weak else ''}")
            else:
                text.append(repr(leaf))
        joined = "|".join(text)
        if _UNSTABLE.search(joined):
            return None
        h.update(joined.encode())
        h.update(b"\x00")
    return h.hexdigest()


_KEEP_OUT_LOCK = threading.Lock()
_KEEP_OUT: list[Any] = [0, None]  # compiles under way, and the option's value before them


def compile_for_storage(lowered: Any) -> Any:
    """`lowered.compile()` for a program to `save_program`, kept out of JAX's own cache:
    an executable that JAX loaded from its cache cannot be serialized again whole."""
    option = "jax_persistent_cache_min_compile_time_secs"
    with _KEEP_OUT_LOCK:  # several threads may compile (the editor's fit runs in one)
        if _KEEP_OUT[0] == 0:
            _KEEP_OUT[1] = getattr(jax.config, option)
            jax.config.update(option, float("inf"))
        _KEEP_OUT[0] += 1
    try:
        return lowered.compile()
    finally:
        with _KEEP_OUT_LOCK:
            _KEEP_OUT[0] -= 1
            if _KEEP_OUT[0] == 0:
                jax.config.update(option, _KEEP_OUT[1])


def forget_program(key: str | None) -> None:
    """Remove the program stored under `key` (one that failed to run)."""
    folder = _programs()
    if key is not None and folder is not None:
        (folder / f"{key}.program").unlink(missing_ok=True)


def _write_atomically(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


@functools.cache
def _register_cpu_kernels() -> None:
    # A stored program may call LAPACK (a fit's linear solve), whose kernels JAX sets up
    # when it first lowers such a call; running one that was not set up crashes the
    # process. jaxlib's own entry point does it at once; else lower a solve (0.5 s).
    try:
        from jaxlib import lapack

        lapack.prepare_lapack_call("getrf_ffi", np.dtype(np.float32))
    except Exception:
        jax.jit(jax.numpy.linalg.solve).lower(jax.numpy.eye(2), jax.numpy.ones(2))


def load_program(key: str | None) -> tuple[Callable, Any] | None:
    """The compiled program stored under `key` and its metadata, or `None`."""
    folder = _programs()
    if key is None or folder is None:
        return None
    path = folder / f"{key}.program"
    try:
        record = pickle.loads(path.read_bytes())
        if record.get("format") != _PROGRAM_FORMAT:
            return None
        from jax.experimental import serialize_executable

        _register_cpu_kernels()
        compiled = serialize_executable.deserialize_and_load(
            record["payload"], record["in_tree"], record["out_tree"]
        )
        os.utime(path)  # recently used: evicted last
    except FileNotFoundError:
        return None
    except Exception:  # a file cut short or written by another build: compile anew
        path.unlink(missing_ok=True)
        return None
    return compiled, record["meta"]


def save_program(key: str | None, compiled: Any, meta: Any = None) -> bool:
    """Store `compiled` (a `jax.stages.Compiled`) under `key` with `meta`, atomically;
    the least recently used programs go beyond `MAX_PROGRAM_BYTES`. Whether it was
    stored (not every program can be serialized)."""
    folder = _programs()
    if key is None or folder is None:
        return False
    try:
        from jax.experimental import serialize_executable

        payload, in_tree, out_tree = serialize_executable.serialize(compiled)
        data = pickle.dumps(
            {
                "format": _PROGRAM_FORMAT,
                "payload": payload,
                "in_tree": in_tree,
                "out_tree": out_tree,
                "meta": meta,
            }
        )
        folder.mkdir(mode=0o700, exist_ok=True)
        _write_atomically(folder / f"{key}.program", data)
        _evict(folder)
    except Exception:
        return False
    return True


def _evict(folder: Path) -> None:
    files = []
    for path in folder.glob("*.program"):
        try:
            st = path.stat()
        except FileNotFoundError:
            continue
        files.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in files)
    for _, size, path in sorted(files):
        if total <= MAX_PROGRAM_BYTES:
            break
        path.unlink(missing_ok=True)
        total -= size


def remember(key: str | None, compute: Callable[[], Any]) -> Any:
    """`compute()`, a small JSON value, kept beside the stored programs under `key`
    (what is otherwise found by tracing, such as a problem's residual count)."""
    folder = _programs()
    path = None if key is None or folder is None else folder / f"{key}.json"
    if path is not None:
        try:
            return json.loads(path.read_text())["value"]
        except (OSError, ValueError, KeyError):
            pass
    value = compute()
    if path is not None:
        try:
            folder.mkdir(mode=0o700, exist_ok=True)
            _write_atomically(path, json.dumps({"value": value}).encode())
        except OSError:
            pass
    return value


def memory_key(*parts: Any) -> Any:
    """A hashable key of what a program of `parts` is compiled from, for this process:
    the pytree structure (static fields included, functions by identity), the leaves
    that are not arrays, and the arrays' shapes and dtypes."""
    leaves, treedef = jax.tree.flatten(parts)
    statics = tuple(None if isinstance(x, jax.Array | np.ndarray) else x for x in leaves)
    avals = tuple(
        (tuple(x.shape), np.dtype(x.dtype), bool(getattr(x, "weak_type", False)))
        for x in leaves
        if isinstance(x, jax.Array | np.ndarray)
    )
    key: Any = (treedef, statics, avals, jax.config.jax_enable_x64)
    try:
        hash(key)
    except TypeError:
        key = (treedef, repr(statics), avals, jax.config.jax_enable_x64)
    return key


class StoredJit:
    """A jitted function whose compiled programs are also kept on disk and found by the
    structure of the arguments (`structure_key`), so that another process calling it
    with arguments of the same structure neither traces nor compiles.

    As `eqx.filter_jit`, arrays are traced and every other leaf is static. The function
    is traced with flowjax's value checks as NaN (`flowjax._misc.checks_as_nan`): where
    a result holds NaN or inf, call the function's checked twin to raise the check's
    message (as the editor's preview does).
    """

    def __init__(self, fn: Callable, name: str, out_like: Callable | None = None):
        self.fn = fn
        self.name = name
        # The result's structure, from the arguments (`out_like(*args)` is shaped as the
        # result): for results holding modules, whose structure JAX cannot write to a
        # file. Without it, the structure is stored with the program when it can be.
        self.out_like = out_like
        self._programs: dict[Any, tuple[Any, Any, list]] = {}
        functools.update_wrapper(self, fn)

    def cache_size(self) -> int:
        """How many programs this process holds (one per argument structure)."""
        return len(self._programs)

    def __call__(self, *args: Any) -> Any:
        leaves, treedef = jax.tree.flatten(args)
        dynamic = [isinstance(x, jax.Array | np.ndarray) for x in leaves]
        arrays = [x for x, d in zip(leaves, dynamic) if d]
        statics = [None if d else x for x, d in zip(leaves, dynamic)]
        mem_key = memory_key(*args)
        entry = self._programs.get(mem_key)
        flat_out = None
        if entry is None:
            entry, flat_out = self._compile(args, treedef, dynamic, statics, arrays)
            self._programs[mem_key] = entry
        compiled, out_def, out_static = entry
        out = iter(compiled(arrays) if flat_out is None else flat_out)
        return jax.tree.unflatten(out_def, [next(out) if s is None else s for s in out_static])

    def _compile(self, args, treedef, dynamic, statics, arrays):
        from ._misc import checks_as_nan

        key = structure_key(self.name, args)
        found = load_program(key)
        if found is not None:
            compiled, meta = found
            if self.out_like is not None:
                out_def, out_static = jax.tree.structure(self.out_like(*args)), None
            elif meta is not None:
                out_def, out_static = meta
            else:
                compiled = None
            try:
                flat_out = None if compiled is None else compiled(arrays)
            except Exception:  # a program stored by another build fails here
                forget_program(key)
            else:
                if flat_out is not None:
                    if out_static is None:
                        out_static = [None] * out_def.num_leaves
                    return (compiled, out_def, out_static), flat_out
        captured = {}

        def flat(arrays):
            it = iter(arrays)
            full = [next(it) if d else s for d, s in zip(dynamic, statics)]
            with checks_as_nan():
                out = self.fn(*jax.tree.unflatten(treedef, full))
            out_leaves, out_def = jax.tree.flatten(out)
            is_array = [isinstance(x, jax.Array) for x in out_leaves]
            captured["meta"] = (out_def, [None if a else x for x, a in zip(out_leaves, is_array)])
            return [x for x, a in zip(out_leaves, is_array) if a]

        compiled = compile_for_storage(jax.jit(flat).lower(arrays))
        meta = captured["meta"]
        if self.out_like is not None:
            expected = jax.tree.structure(self.out_like(*args))
            if meta[0] != expected or any(s is not None for s in meta[1]):
                key = None  # not shaped as promised: this process only
            stored = None
        else:
            try:  # only a structure that reads back the same
                back = pickle.loads(pickle.dumps(meta))
                stored = meta if back[0] == meta[0] and back[1] == meta[1] else None
            except Exception:
                stored = None
            if stored is None:
                key = None
        save_program(key, compiled, stored)
        return (compiled, meta[0], meta[1]), None
