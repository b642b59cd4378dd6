"""Fast per-tick evaluation of CasADi Functions: compiled once, cached, called through buffers.

The clear path calls a CasADi Function in its virtual machine with numpy conversions on
every call (~150-300 us for a whole tick). The fast path:

1. generates C code for the Function (``casadi.CodeGenerator``), compiles it with the
   system C compiler into a shared library, and caches the library on disk keyed by a
   content key (a hash of the Function's serialisation, the CasADi version and the
   compiler flags; built once per machine), with a manifest beside it (``<name>_<key>.json``:
   key, CasADi version, flags, size, SHA-256). A library is loaded only from the very file
   descriptor whose checksum verified against its manifest, so a truncated, corrupt, foreign
   or unreadable artefact is never loaded (no crash inside it): it is rebuilt once, with one
   warning line. Compilers run in their own process group, killed with rcmkit (SIGINT,
   SIGTERM, and SIGKILL through ``PR_SET_PDEATHSIG``); a killed build's folder is removed by
   the next build. Where no compiler exists, or compilation fails, it falls back to the VM
   Function;
2. calls it through CasADi's buffer API (``Function.buffer``) with preallocated,
   contiguous numpy input and output arrays, so a call allocates nothing and converts
   nothing; outputs are views reshaped (column-major, as CasADi stores them) once.

``RCMKIT_COMPILE=0`` disables compilation (VM fallback, still buffered);
``RCMKIT_CACHE`` sets the cache folder (default ``~/.cache/rcmkit``).
Tests hold the fast and clear paths to the same numbers (<= 1e-12).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import signal
import stat
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from toolkit.core.exceptions import OptionError

log = logging.getLogger(__name__)

_COMPILED: dict[str, ca.Function] = {}

#: How many :class:`FastFunction` objects were made and how many compilations ran (or were
#: loaded from the disk cache) in this process: the structural evidence that a method's
#: set-up (``Method.prepare``) did all one-off work before the first tick.
STATS = {"fast_functions": 0, "compiled_loads": 0}


def cache_dir() -> Path:
    """Folder of the compiled-Function cache."""
    d = os.environ.get("RCMKIT_CACHE")
    return Path(d) if d else Path.home() / ".cache" / "rcmkit"


def compiler() -> str | None:
    """The C compiler used for code generation, or None if none is found."""
    for cc in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def compile_enabled() -> bool:
    """Whether compilation is enabled (``RCMKIT_COMPILE`` not set to 0) and a compiler exists."""
    return os.environ.get("RCMKIT_COMPILE", "1") != "0" and compiler() is not None


def function_key(f: ca.Function, flags: str) -> str:
    """Stable hash of a Function (its serialisation), the CasADi version and compiler flags."""
    h = hashlib.sha256()
    ser = f.serialize()  # once: large Functions take ~0.1 s to serialise
    h.update(ser.encode() if isinstance(ser, str) else ser)
    h.update(ca.__version__.encode())
    h.update(flags.encode())
    return h.hexdigest()[:24]


#: Schema of the manifest beside each compiled artefact.
MANIFEST_SCHEMA = "rcmkit.compiled/1"
#: Prefix of a build folder: ``.build-<pid>-<random>`` (a dead pid's folder is removed).
BUILD_PREFIX = ".build-"


def artefact_paths(name: str, key: str) -> tuple[Path, Path]:
    """The shared library of Function ``name`` under content ``key`` and its manifest."""
    d = cache_dir()
    return d / f"{name}_{key}.so", d / f"{name}_{key}.json"


def _sha256(fd: int) -> str:
    h = hashlib.sha256()
    os.lseek(fd, 0, os.SEEK_SET)
    while True:
        block = os.read(fd, 1 << 20)
        if not block:
            break
        h.update(block)
    return h.hexdigest()


def _verified(name: str, key: str, flags: str) -> tuple[int | None, str]:
    """An open descriptor of the artefact of (name, key) whose checksum is verified, or why not.

    The manifest must name the same content key, CasADi version and compiler flags, and
    the library's size and SHA-256 must be the manifest's. The descriptor is of the very
    file that was hashed (opened once, without following links), so what is then loaded
    is what was checked.
    """
    so, man = artefact_paths(name, key)
    if not so.exists() and not so.is_symlink():
        return None, "absent"
    try:
        rec = json.loads(man.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, "has no manifest"
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return None, f"has an unreadable manifest ({type(e).__name__})"
    want = {"schema": MANIFEST_SCHEMA, "name": name, "key": key, "casadi": ca.__version__,
            "flags": flags}
    if not isinstance(rec, dict) or any(rec.get(k) != v for k, v in want.items()):
        return None, "has a manifest of another Function, CasADi version or flags"
    try:
        fd = os.open(so, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as e:
        return None, f"is unreadable ({e.strerror})"
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size != rec.get("size") \
                or _sha256(fd) != rec.get("sha256"):
            os.close(fd)
            return None, "fails its checksum (truncated, corrupt or foreign)"
    except OSError as e:
        os.close(fd)
        return None, f"is unreadable ({e.strerror})"
    return fd, ""


def is_cached(f: ca.Function, flags: str = "-O1", key: str | None = None) -> bool:
    """Whether :func:`compiled` would load ``f`` from the disk cache (no compilation).

    True only for an artefact whose manifest and checksum verify.
    """
    key = key or function_key(f, flags)
    if key in _COMPILED:
        return True
    fd, _ = _verified(f.name(), key, flags)
    if fd is None:
        return False
    os.close(fd)
    return True


def _clean_builds(d: Path) -> None:
    """Remove build folders of compilations whose process is gone (killed mid-build)."""
    from toolkit.core.runfile import pid_alive

    for p in d.glob(f"{BUILD_PREFIX}*"):
        try:
            pid = int(p.name[len(BUILD_PREFIX):].split("-", 1)[0])
        except ValueError:
            continue
        if p.is_dir() and not p.is_symlink() and not pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """In the compiler's process: get SIGKILL when rcmkit dies (Linux ``PR_SET_PDEATHSIG``)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, 9)  # PR_SET_PDEATHSIG, SIGKILL
    except Exception:  # noqa: BLE001, S110 - not Linux: the group is still killed on errors
        pass


def _run_compiler(cmd: list[str]) -> None:
    """Run the compiler in its own process group; on any exception (SIGINT, SIGTERM) kill it all.

    Raises:
        subprocess.CalledProcessError: the compiler failed.
    """
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,  # noqa: S603
                            start_new_session=True, preexec_fn=_die_with_parent)  # noqa: PLW1509
    try:
        out, err = proc.communicate()
    except BaseException:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except OSError:
            pass
        proc.wait()
        raise
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, cmd, out, err)


def _build(f: ca.Function, key: str, flags: str) -> None:
    """Generate C for ``f``, compile it and install the library and its manifest atomically.

    Raises:
        OSError, subprocess.CalledProcessError: the build failed.
    """
    from toolkit.core.runfile import atomic_write_bytes

    so, man = artefact_paths(f.name(), key)
    d = so.parent
    d.mkdir(parents=True, exist_ok=True)
    _clean_builds(d)
    with tempfile.TemporaryDirectory(dir=d, prefix=f"{BUILD_PREFIX}{os.getpid()}-") as tmp:
        cname = f"{f.name()}_{key}.c"
        cg = ca.CodeGenerator(cname, {"with_header": False})
        cg.add(f)
        cg.generate(tmp + os.sep)
        tmp_so = Path(tmp) / (so.name + ".part")
        _run_compiler([compiler() or "gcc", *flags.split(), "-fPIC", "-shared",
                       str(Path(tmp) / cname), "-o", str(tmp_so), "-lm"])
        fd = os.open(tmp_so, os.O_RDONLY)
        try:
            rec = {"schema": MANIFEST_SCHEMA, "name": f.name(), "key": key,
                   "casadi": ca.__version__, "flags": flags, "compiler": compiler(),
                   "size": os.fstat(fd).st_size, "sha256": _sha256(fd)}
        finally:
            os.close(fd)
        if so.is_symlink():
            so.unlink()
        os.replace(tmp_so, so)  # atomic: concurrent builders never see a partial file
        text = json.dumps(rec, indent=1) + "\n"
        if man.is_symlink():
            man.unlink()
        atomic_write_bytes(man, lambda fo: fo.write(text.encode()))


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}"[:160]


def _load_verified(name: str, fd: int, so: Path) -> ca.Function:
    """``ca.external`` of the library open as ``fd`` (the descriptor that was hashed).

    CasADi takes a path ending in ``.so``: a private link ``<build folder>/lib.so`` to
    ``/proc/self/fd/<fd>`` gives the dynamic loader that very file, not whatever ``so``
    names by then. Without ``/proc`` the path is used.
    """
    proc = f"/proc/self/fd/{fd}"
    if not os.path.exists(proc):
        return ca.external(name, str(so))
    tmp = tempfile.mkdtemp(dir=so.parent, prefix=f"{BUILD_PREFIX}{os.getpid()}-")
    try:
        link = Path(tmp) / "lib.so"
        link.symlink_to(proc)
        return ca.external(name, str(link))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def compiled(f: ca.Function, flags: str = "-O1", key: str | None = None) -> ca.Function:
    """A compiled equivalent of ``f`` (cached), or ``f`` itself if compilation is unavailable.

    The cached library is loaded only after its manifest (content key, CasADi version,
    compiler flags) and its SHA-256 verify (:func:`_verified`), from the descriptor that was
    hashed; a corrupt, foreign, unverifiable or unreadable artefact is rebuilt once, with one
    warning line, and if that fails too the CasADi VM is used (one more line).

    Args:
        f: the CasADi Function (SX or MX).
        flags: compiler optimisation flags (-O1 compiles ~2x faster than -O2 and runs
            within ~5% of it on the tick Functions).
        key: :func:`function_key` of ``(f, flags)`` when already computed.
    """
    if not compile_enabled():
        return f
    key = key or function_key(f, flags)
    if key in _COMPILED:
        return _COMPILED[key]
    name = f.name()
    so, _ = artefact_paths(name, key)
    fd, why = _verified(name, key, flags)
    if fd is None:
        if why != "absent":
            log.warning("compiled cache: %s %s; rebuilding it", so.name, why)
        try:
            _build(f, key, flags)
        except (OSError, subprocess.CalledProcessError) as e:
            log.warning("compilation of %s failed (%s); using the CasADi VM", name, _one_line(e))
            return f
        fd, why = _verified(name, key, flags)
        if fd is None:
            log.warning("compiled cache: the rebuilt %s %s; using the CasADi VM", so.name, why)
            return f
    try:
        fc = _load_verified(name, fd, so)
    except (RuntimeError, OSError) as e:
        log.warning("loading %s failed (%s); using the CasADi VM", so.name, _one_line(e))
        return f
    finally:
        os.close(fd)
    _COMPILED[key] = fc
    STATS["compiled_loads"] += 1
    return fc


class FastFunction:
    """A CasADi Function called through preallocated buffers (no per-call allocation).

    Outputs must be dense (wrap expressions in ``casadi.densify``). ``__call__`` copies the
    inputs into the input buffers, runs the Function and returns the dict of output views
    (vectors 1-D, matrices 2-D column-major views, scalars 0-D), *overwritten by the next
    call*: copy what you keep.

    Args:
        f: the Function.
        compile: compile it (cached) when possible; otherwise use the VM.
        flags: compiler flags (e.g. ``"-O2 -fopenmp"`` for an OpenMP ``map``).

    Raises:
        OptionError: a sparse input or output (also at call time: a wrong number of inputs).
    """

    def __init__(self, f: ca.Function, compile: bool = True, flags: str = "-O1"):
        for i in range(f.n_in()):
            if not f.sparsity_in(i).is_dense():
                raise OptionError(f"input {f.name_in(i)} of {f.name()} is sparse")
        for i in range(f.n_out()):
            if not f.sparsity_out(i).is_dense():
                raise OptionError(f"output {f.name_out(i)} of {f.name()} is sparse; densify it")
        self.clear = f
        self.f = compiled(f, flags) if compile else f
        self.is_compiled = self.f is not f
        self._buf, self._eval = self.f.buffer()
        self.inputs = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.raw = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.inputs):
            self._buf.set_arg(i, memoryview(a))  # type: ignore[arg-type]
        for i, r in enumerate(self.raw):
            self._buf.set_res(i, memoryview(r))  # type: ignore[arg-type]
        self.names_in = [f.name_in(i) for i in range(f.n_in())]
        self.names_out = [f.name_out(i) for i in range(f.n_out())]
        self.out: dict[str, np.ndarray] = {}
        STATS["fast_functions"] += 1
        for i, r in enumerate(self.raw):
            n1, n2 = f.size_out(i)
            if n1 * n2 == 1:
                view = r.reshape(())
            elif n2 == 1:
                view = r
            else:
                view = r.reshape((n1, n2), order="F")
            self.out[f.name_out(i)] = view

    def raw_out(self, name: str) -> np.ndarray:
        """The flat (column-major) buffer of output ``name``: the memory the views share."""
        return self.raw[self.names_out.index(name)]

    def bind_input(self, i: int, array: np.ndarray) -> None:
        """Read input ``i`` from ``array`` itself (e.g. another FastFunction's ``raw_out``).

        No copy is made at call time: the Function reads whatever ``array`` holds when it
        runs (:meth:`run`). ``array`` must be a contiguous float64 vector of the input's size.

        Raises:
            OptionError: wrong size, dtype or layout.
        """
        n = self.clear.nnz_in(i)
        if array.dtype != np.float64 or array.ndim != 1 or array.size != n \
                or not array.flags["C_CONTIGUOUS"]:
            raise OptionError(f"input {self.names_in[i]} of {self.clear.name()} needs a "
                              f"contiguous float64 vector of {n}")
        self.inputs[i] = array
        self._buf.set_arg(i, memoryview(array))  # type: ignore[arg-type]

    def run(self) -> dict[str, np.ndarray]:
        """Evaluate on the current contents of the input buffers (no copies)."""
        self._eval()
        return self.out

    def __call__(self, *args: Any) -> dict[str, np.ndarray]:
        """Evaluate at positional inputs; returns the output views."""
        if len(args) != len(self.inputs):
            raise OptionError(f"{self.clear.name()} takes {len(self.inputs)} inputs, got {len(args)}")
        # Inputs are scalars, vectors, or matrices given as their flat column-major vector
        # (an (N, 7) C-ordered array's ravel() is the column-major vector of a (7, N) input).
        for buf, a in zip(self.inputs, args):
            buf[:] = a
        self._eval()
        return self.out

    def call_clear(self, *args: Any) -> dict[str, np.ndarray]:
        """Evaluate the clear (VM, unbuffered) Function: the reference the fast path must match."""
        res = self.clear(*args)
        out = {}
        for i in range(self.clear.n_out()):
            a = np.array(res[i] if isinstance(res, (list, tuple)) else res).astype(float)
            n1, n2 = self.clear.size_out(i)
            out[self.clear.name_out(i)] = a.reshape(()) if n1 * n2 == 1 else (a.ravel() if n2 == 1 else a)
        return out


def dense_function(name: str, inputs: list, outputs: dict[str, ca.SX], names_in: list[str]) -> ca.Function:
    """A Function with every output densified (as :class:`FastFunction` requires)."""
    return ca.Function(name, inputs, [ca.densify(v) for v in outputs.values()], names_in, list(outputs))


_MAPPED: dict[tuple[str, int], FastFunction] = {}


def map_eval(f: ca.Function, args: list[np.ndarray], chunk: int = 1024,
             compile: bool = True) -> list[np.ndarray]:
    """Evaluate ``f`` on K states at once, as ``f.map(K)`` would, through a compiled map.

    One mapped Function of fixed size ``chunk`` is compiled (and cached) per ``f``; the K
    states are evaluated chunk by chunk (the last chunk padded by repeating its last state),
    so runs of any length reuse the same compiled code.

    Args:
        f: the per-state Function (dense inputs and outputs).
        args: one array per input of shape ``(rows_i, cols_i * K)`` (``f.map(K)``'s layout).
        chunk: states per compiled call.
        compile: compile the mapped Function (else the VM is used).

    Returns:
        One array per output of shape ``(rows_o, cols_o * K)``.
    """
    cols_in = [f.size2_in(i) for i in range(f.n_in())]
    K = args[0].shape[1] // cols_in[0]
    key = (f.serialize() if compile else f.name(), chunk)
    if key not in _MAPPED:
        g = f.map(chunk)
        sym = g.mx_in()
        outs = g.call(sym)
        _MAPPED[key] = FastFunction(
            dense_function(f"{f.name()}_map{chunk}", sym,
                           {g.name_out(i): outs[i] for i in range(g.n_out())},
                           [g.name_in(i) for i in range(g.n_in())]), compile=compile)
    ff = _MAPPED[key]
    outs_acc: list[list[np.ndarray]] = [[] for _ in range(f.n_out())]
    for start in range(0, K, chunk):
        n = min(chunk, K - start)
        call_args = []
        for a, c in zip(args, cols_in):
            block = np.asarray(a, dtype=float)[:, start * c:(start + n) * c]
            if n < chunk:  # pad with the last state
                block = np.concatenate([block, np.tile(block[:, -c:], (1, chunk - n))], axis=1)
            call_args.append(block.ravel(order="F"))
        res = ff(*call_args)
        for i in range(f.n_out()):
            r, c = f.size_out(i)
            v = res[f.name_out(i)]
            v2 = np.asarray(v).reshape(r, c * chunk, order="F") if v.ndim < 2 else v
            outs_acc[i].append(np.array(v2[:, : n * c]))
    return [np.concatenate(o, axis=1) for o in outs_acc]
