"""Generated C code of the switch decision, with a header that names the certificate it deploys.

:func:`export_switch` writes, into one directory:

* ``toolbox_switch_casadi.c`` / ``.h``: CasADi's code generator (``CodeGenerator``) on the decision Function of
  :func:`toolbox.deploy.casadi_filter.casadi_switch` (pure C, no libtorch, no CasADi runtime);
* ``toolbox_switch.h``: the identity of the certificate as ``#define`` strings (the network hashes, δ, Û's
  thresholds, the certified numerics) and the entry points;
* ``toolbox_switch.c``: ``toolbox_switch_identity()`` (the identity as one JSON string), ``toolbox_switch_decide``
  (one state) and ``toolbox_switch_decide_batch``;
* ``identity.json``: the same identity, for people and tools.

:func:`load_compiled` compiles the directory with the system C compiler and calls it through ctypes; given a
certificate, it refuses a library whose identity is not that certificate's, naming both.

The generated ``casadi_mtimes_dense`` accumulates each output over the inner index in the order i, j, k; the
export reorders its loops to i, k, j (:data:`MTIMES_PATCH`), which adds the same products to each output
in the same order (bit-identical results) but lets the compiler vectorise the dense layers of V.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import math
import os
import shutil
import subprocess
import tempfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import casadi as ca
import numpy as np

from toolbox.deploy.casadi_filter import SwitchFunctions, casadi_switch
from toolbox.deploy.identity import deployment_identity, identity_mismatches
from toolbox.filters import MaxMinFallback
from toolbox.filters.numerics import batched_numerics
from toolbox.identity import object_hash

__all__ = ["ExportIdentity", "CompiledSwitch", "export_switch", "load_compiled", "compile_library",
           "DEFAULT_CFLAGS", "MTIMES_PATCH", "COMPARED_FIELDS"]

CASADI_SOURCE = "toolbox_switch_casadi.c"
HEADER = "toolbox_switch.h"
WRAPPER = "toolbox_switch.c"
IDENTITY_FILE = "identity.json"
LIBRARY = "libtoolbox_switch.so"
BUILD_STAMP = "build.sha256"

DEFAULT_CFLAGS = ("-O3", "-march=native", "-ffp-contract=off")
"""Compiler flags: optimised for the machine that compiles (the deployment target); no fused multiply–add
contraction, so each product and sum rounds as in CasADi's own float64 evaluation."""

COMPARED_FIELDS = ("scenario", "level", "value_hash", "inference_score_hash", "opponent_hash", "inference_threshold",
                   "bound_thresholds", "backend", "dtype")
"""The identity fields :func:`load_compiled` compares with a certificate's (the certificate's own field names)."""

MTIMES_PATCH = (
    """    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<nrow_x; ++j) {
        for (k=0; k<ncol_x; ++k) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }""",
    """    for (i=0; i<ncol_y; ++i) {
      for (k=0; k<ncol_x; ++k) {
        for (j=0; j<nrow_x; ++j) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }""")
"""(CasADi's dense z += X y loop nest, the same with the two inner loops swapped): every z[j] still adds
x[j, k] y[k] for k = 0, 1, … in order, so the sums are bit-identical, and the inner loop is unit-stride."""


@dataclass(frozen=True)
class ExportIdentity:
    """What an exported decision is: the certificate's identification fields and the exported numerics.

    Attributes:
        scenario: the scenario's name.
        level: δ.
        value_hash: content hash of V (:func:`toolbox.identity.object_hash`).
        inference_score_hash: content hash of h_L of the certificate's region ("" without a certificate or for
            DirectCP).
        opponent_hash: content hash of the opponent the certificate was verified against ("" without one).
        inference_threshold: the certificate's h_L threshold (None without one or for DirectCP).
        bound_thresholds: the thresholds ε_θ of Û (() for the full box D).
        backend: the numerics the certificate's rollouts ran on (without a certificate: what ``verify`` would
            record for this filter, e.g. "torch-batched").
        dtype: their floating type (e.g. "float32").
        fallback_hash: content hash of π^shield's network (the certificate does not record it).
        fallback: "exact" (the max–min over E(z) ∪ {π_net}) or "network".
        filter: the filter's ``describe()``.
        certificate_sha256: SHA-256 of the certificate's JSON ("" without one).
        exported_numerics: what the C code computes: "casadi-codegen float64".
        casadi_version: the CasADi that generated the code.
    """

    scenario: str
    level: float
    value_hash: str
    inference_score_hash: str
    opponent_hash: str
    inference_threshold: float | None
    bound_thresholds: tuple[float, ...]
    backend: str
    dtype: str
    fallback_hash: str
    fallback: str
    filter: str
    certificate_sha256: str = ""
    exported_numerics: str = "casadi-codegen float64"
    casadi_version: str = ca.CasadiMeta.version()

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no spaces): the string the C code returns."""
        return json.dumps(asdict(self), sort_keys=True, separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> "ExportIdentity":
        data = json.loads(text)
        if not isinstance(data, dict) or set(data) != {f.name for f in fields(cls)}:
            raise ValueError(f"not an export identity: {text[:200]!r}")
        data["bound_thresholds"] = tuple(data["bound_thresholds"])
        return cls(**data)

    @classmethod
    def of(cls, safety_filter, certificate=None) -> "ExportIdentity":
        """The identity of ``safety_filter``, deployed under ``certificate`` (a
        :class:`~toolbox.conformal.Certificate`, or None).

        Raises:
            ValueError: if the certificate is about another scenario, level, V or Û.
        """
        fallback = safety_filter.fallback
        network = fallback.network if isinstance(fallback, MaxMinFallback) else fallback
        thresholds = tuple(getattr(safety_filter.bound, "thresholds", ()))
        backend, dtype = batched_numerics(safety_filter.scenario)
        scenario, level = str(safety_filter.scenario.name), float(safety_filter.level)
        value_hash, bound_thresholds = object_hash(safety_filter.value), tuple(float(t) for t in thresholds)
        kind = "exact" if isinstance(fallback, MaxMinFallback) else "network"
        if certificate is None:
            return cls(scenario=scenario, level=level, value_hash=value_hash, inference_score_hash="",
                       opponent_hash="", inference_threshold=None, bound_thresholds=bound_thresholds, backend=backend,
                       dtype=dtype, fallback_hash=object_hash(network), fallback=kind, filter=safety_filter.describe())
        deployed = deployment_identity(safety_filter, scenario=safety_filter.scenario)
        different = identity_mismatches(certificate, deployed)
        if different:
            raise ValueError("the certificate is not about this filter: " + "; ".join(
                f"{k}: certificate {a!r}, filter {b!r}" for k, (a, b) in different.items()))
        return cls(scenario=scenario, level=level, value_hash=value_hash,
                   inference_score_hash=certificate.inference_score_hash, opponent_hash=certificate.opponent_hash,
                   inference_threshold=certificate.inference_threshold, bound_thresholds=bound_thresholds,
                   backend=certificate.backend, dtype=certificate.dtype, fallback_hash=object_hash(network),
                   fallback=kind, filter=safety_filter.describe(),
                   certificate_sha256=hashlib.sha256(certificate.to_json().encode()).hexdigest())

    def differences(self, certificate) -> dict[str, tuple]:
        """The :data:`COMPARED_FIELDS` on which ``certificate`` differs, as ``{name: (certificate's, this)}``."""
        out = {}
        for name in COMPARED_FIELDS:
            theirs, ours = getattr(certificate, name), getattr(self, name)
            if name == "bound_thresholds":
                theirs = tuple(float(t) for t in theirs)
            if name == "level":
                same = math.isclose(float(theirs), float(ours), rel_tol=0.0, abs_tol=1e-12)
            else:
                same = theirs == ours
            if not same:
                out[name] = (theirs, ours)
        return out


def _c_string(text: str) -> str:
    return json.dumps(text, ensure_ascii=True)  # a valid C string literal for ASCII JSON


def _define_text(value) -> str:
    """A field as its #define string: numbers by repr, tuples comma-separated, None as ""."""
    if value is None:
        return ""
    if isinstance(value, (tuple, list)):
        return ",".join(repr(float(v)) for v in value)
    return repr(value) if isinstance(value, float) else str(value)


def _header(identity: ExportIdentity, functions: SwitchFunctions, n: int, m_e: int) -> str:
    defines = "\n".join(f"#define TOOLBOX_SWITCH_{name.upper()} {_c_string(_define_text(value))}"
                        for name, value in asdict(identity).items())
    return f"""/* The certified switch filter, exported by toolbox (toolbox.deploy.codegen). Do not edit. */
#ifndef TOOLBOX_SWITCH_H
#define TOOLBOX_SWITCH_H

#ifdef __cplusplus
extern "C" {{
#endif

/* The certificate's identity: what the code was exported from. */
{defines}
#define TOOLBOX_SWITCH_IDENTITY {_c_string(identity.to_json())}

#define TOOLBOX_SWITCH_STATE_DIM {n}
#define TOOLBOX_SWITCH_CONTROL_DIM {m_e}
#define TOOLBOX_SWITCH_N_CANDIDATES {functions.n_candidates}

/* Status codes (toolbox.filters.FilterStatus). */
#define TOOLBOX_SWITCH_TASK 0
#define TOOLBOX_SWITCH_FALLBACK 1
#define TOOLBOX_SWITCH_NAN_VALUE 5
#define TOOLBOX_SWITCH_EMPTY_BOUND 6
#define TOOLBOX_SWITCH_TASK_CLIPPED 7

/* The identity above as one JSON string. */
const char* toolbox_switch_identity(void);

/* One decision: z (STATE_DIM), u_task (CONTROL_DIM) -> u (CONTROL_DIM), status, worst case. Returns 0 on
   success. Not reentrant: it uses static work memory (call toolbox_switch_decide_work for threads). */
int toolbox_switch_decide(const double* z, const double* u_task, double* u, double* status, double* worst);

/* The same with caller-provided work memory of toolbox_switch_work_size() ints and doubles. */
int toolbox_switch_work_size(long long* n_int, long long* n_real);
int toolbox_switch_decide_work(const double* z, const double* u_task, double* u, double* status, double* worst,
                               long long* iw, double* w);

/* n decisions, row-major z (n x STATE_DIM) and u_task (n x CONTROL_DIM). Returns the first nonzero code. */
int toolbox_switch_decide_batch(long long n, const double* z, const double* u_task, double* u, double* status,
                                double* worst);

#ifdef __cplusplus
}}
#endif

#endif
"""


def _wrapper(name: str, n: int, m_e: int, sz_arg: int, sz_res: int, sz_iw: int, sz_w: int) -> str:
    return f"""/* Entry points of the exported switch filter (toolbox.deploy.codegen). Do not edit. */
#include "toolbox_switch.h"
#include "toolbox_switch_casadi.h"

const char* toolbox_switch_identity(void) {{ return TOOLBOX_SWITCH_IDENTITY; }}

int toolbox_switch_work_size(long long* n_int, long long* n_real) {{
  *n_int = {max(sz_iw, 1)};
  *n_real = {max(sz_w, 1)};
  return 0;
}}

int toolbox_switch_decide_work(const double* z, const double* u_task, double* u, double* status, double* worst,
                               long long* iw, double* w) {{
  const casadi_real* arg[{max(sz_arg, 2)}];
  casadi_real* res[{max(sz_res, 3)}];
  arg[0] = z; arg[1] = u_task;
  res[0] = u; res[1] = status; res[2] = worst;
  return {name}(arg, res, (casadi_int*)iw, w, 0);
}}

static long long toolbox_switch_iw[{max(sz_iw, 1)}];
static double toolbox_switch_w[{max(sz_w, 1)}];

int toolbox_switch_decide(const double* z, const double* u_task, double* u, double* status, double* worst) {{
  return toolbox_switch_decide_work(z, u_task, u, status, worst, toolbox_switch_iw, toolbox_switch_w);
}}

int toolbox_switch_decide_batch(long long n, const double* z, const double* u_task, double* u, double* status,
                                double* worst) {{
  long long r;
  int flag;
  for (r = 0; r < n; ++r) {{
    flag = toolbox_switch_decide(z + r * {n}, u_task + r * {m_e}, u + r * {m_e}, status + r, worst + r);
    if (flag) return flag;
  }}
  return 0;
}}
"""


def export_switch(safety_filter, out_dir: str | os.PathLike, *, certificate=None, ego_candidates=None
                  ) -> ExportIdentity:
    """Write the C code of ``safety_filter``'s decision and its identity header into ``out_dir``.

    Args:
        safety_filter: a :class:`~toolbox.filters.SwitchFilter` that :func:`~toolbox.deploy.casadi_filter.casadi_switch`
            exports (e.g. ``make_filter(sc, "switch", level=0.1)``).
        out_dir: the directory (created if missing; the files above are overwritten).
        certificate: the :class:`~toolbox.conformal.Certificate` the code deploys under, or None (the header
            then records the filter's own identity, with empty h_L and opponent hashes).
        ego_candidates: E(z) as a CasADi Function, for scenarios that declare it in torch only.

    Returns:
        The :class:`ExportIdentity` written into the header.

    Raises:
        ValueError: a filter that does not export, or a certificate about another filter.
    """
    identity = ExportIdentity.of(safety_filter, certificate)
    functions = casadi_switch(safety_filter, ego_candidates=ego_candidates)
    decision = functions.decision
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    generator = ca.CodeGenerator(CASADI_SOURCE, {"with_header": True, "casadi_int": "long long int"})
    generator.add(decision)
    with tempfile.TemporaryDirectory() as scratch:  # CodeGenerator writes into a directory ending in a separator
        generator.generate(scratch + os.sep)
        source = Path(scratch, CASADI_SOURCE).read_text()
        casadi_header = Path(scratch, CASADI_SOURCE[:-2] + ".h").read_text()
    source = source.replace(*MTIMES_PATCH)
    (out / CASADI_SOURCE).write_text(source)
    (out / (CASADI_SOURCE[:-2] + ".h")).write_text(casadi_header)
    n, m_e = decision.numel_in(0), decision.numel_in(1)
    sz_arg, sz_res, sz_iw, sz_w = decision.sz_arg(), decision.sz_res(), decision.sz_iw(), decision.sz_w()
    (out / HEADER).write_text(_header(identity, functions, n, m_e))
    (out / WRAPPER).write_text(_wrapper(decision.name(), n, m_e, sz_arg, sz_res, sz_iw, sz_w))
    (out / IDENTITY_FILE).write_text(json.dumps(asdict(identity), indent=2, sort_keys=True) + "\n")
    return identity


def compile_library(directory: str | os.PathLike, *, compiler: str | None = None,
                    cflags: tuple[str, ...] = DEFAULT_CFLAGS) -> Path:
    """Compile an exported directory into ``libtoolbox_switch.so`` (``cc <cflags> -shared -fPIC … -lm``).

    The library is rebuilt only when the sources or the command changed (``build.sha256`` records the
    SHA-256 of both).

    Args:
        directory: what :func:`export_switch` wrote.
        compiler: the C compiler (default: ``$CC`` or ``cc``).
        cflags: optimisation and code-generation flags.

    Returns:
        The library's path.

    Raises:
        FileNotFoundError: a directory without the exported sources, or no C compiler.
        RuntimeError: the compiler failed (its output is in the message).
    """
    d = Path(directory)
    sources = [d / CASADI_SOURCE, d / WRAPPER]
    missing = [str(p) for p in sources + [d / HEADER] if not p.exists()]
    if missing:
        raise FileNotFoundError(f"directory {d} holds no exported switch filter: missing {missing}")
    cc = compiler or os.environ.get("CC") or "cc"
    if shutil.which(cc) is None:
        raise FileNotFoundError(f"no C compiler {cc!r} on PATH (set CC or pass compiler=)")
    library = d / LIBRARY
    command = [cc, *cflags, "-shared", "-fPIC", *map(str, sources), "-o", str(library), "-lm"]
    digest = hashlib.sha256(" ".join(command).encode())
    for path in sources + [d / HEADER, d / (CASADI_SOURCE[:-2] + ".h")]:
        digest.update(path.read_bytes())
    stamp = d / BUILD_STAMP
    if library.exists() and stamp.exists() and stamp.read_text() == digest.hexdigest():
        return library  # built from these very sources with this very command
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"compiling {d} failed ({' '.join(command)}):\n{done.stderr[-4000:]}")
    stamp.write_text(digest.hexdigest())
    return library


class CompiledSwitch:
    """The compiled decision, called through ctypes (made by :func:`load_compiled`).

    Attributes:
        identity: the :class:`ExportIdentity` the library returns.
        path: the library.
        state_dim: n.
        control_dim: m_e.
    """

    def __init__(self, path: Path, state_dim: int, control_dim: int) -> None:
        self.path = Path(path)
        # dlopen returns the library already loaded under a path: load a copy named by the build's digest
        stamp = self.path.parent / BUILD_STAMP
        digest = stamp.read_text()[:16] if stamp.exists() else hashlib.sha256(self.path.read_bytes()).hexdigest()[:16]
        loaded = self.path.with_name(f"{self.path.stem}.{digest}.so")
        if not loaded.exists():
            shutil.copyfile(self.path, loaded)
        self._lib = ctypes.CDLL(str(loaded))
        self._lib.toolbox_switch_identity.restype = ctypes.c_char_p
        double_p = ctypes.POINTER(ctypes.c_double)
        self._lib.toolbox_switch_decide.argtypes = [double_p] * 5
        self._lib.toolbox_switch_decide.restype = ctypes.c_int
        self._lib.toolbox_switch_decide_batch.argtypes = [ctypes.c_longlong] + [double_p] * 5
        self._lib.toolbox_switch_decide_batch.restype = ctypes.c_int
        self.identity = ExportIdentity.from_json(self._lib.toolbox_switch_identity().decode())
        self.state_dim, self.control_dim = state_dim, control_dim
        self._z = np.zeros(state_dim)
        self._u_task = np.zeros(control_dim)
        self._u = np.zeros(control_dim)
        self._status = np.zeros(1)
        self._worst = np.zeros(1)
        self._pointers = [a.ctypes.data_as(double_p) for a in (self._z, self._u_task, self._u, self._status,
                                                               self._worst)]

    def decide(self, z, u_task) -> tuple[np.ndarray, int, float]:
        """(u (m_e,), status, worst case) for one state z (n,) and task action (m_e,), float64.

        Raises:
            ValueError: on a wrong shape or a non-finite input.
        """
        self._z[:] = _checked("z", z, self.state_dim)
        self._u_task[:] = _checked("u_task", u_task, self.control_dim)
        flag = self._lib.toolbox_switch_decide(*self._pointers)
        if flag:
            raise RuntimeError(f"the compiled decision returned {flag}")
        return self._u.copy(), int(self._status[0]), float(self._worst[0])

    def decide_batch(self, states, task_actions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u (B, m_e), status (B,) int, worst (B,)) for B states (B, n) and task actions (B, m_e), in one C loop."""
        z = np.ascontiguousarray(_checked("states", states, self.state_dim, batch=True))
        u_task = np.ascontiguousarray(_checked("task_actions", task_actions, self.control_dim, batch=True))
        if z.shape[0] != u_task.shape[0]:
            raise ValueError(f"states and task_actions must have as many rows, got {z.shape[0]} and {u_task.shape[0]}")
        B = z.shape[0]
        u, status, worst = np.zeros((B, self.control_dim)), np.zeros(B), np.zeros(B)
        double_p = ctypes.POINTER(ctypes.c_double)
        flag = self._lib.toolbox_switch_decide_batch(B, *(a.ctypes.data_as(double_p) for a in (z, u_task, u, status,
                                                                                               worst)))
        if flag:
            raise RuntimeError(f"the compiled decision returned {flag}")
        return u, status.astype(np.int64), worst

    @property
    def raw_decide(self):
        """(the C function ``toolbox_switch_decide``, its argument pointers, the numpy buffers they point to:
        z, u_task, u, status, worst), for latency measurements without the Python-side checks."""
        return self._lib.toolbox_switch_decide, self._pointers, (self._z, self._u_task, self._u, self._status,
                                                                 self._worst)

    def identity_call(self) -> bytes:
        """The raw ``toolbox_switch_identity()`` call (the ctypes overhead of a trivial C call)."""
        return self._lib.toolbox_switch_identity()


def _checked(name: str, x, size: int, *, batch: bool = False) -> np.ndarray:
    a = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
    shape_ok = a.ndim == 2 and a.shape[1] == size if batch else a.shape == (size,)
    if not shape_ok:
        expected = f"(batch, {size})" if batch else f"({size},)"
        raise ValueError(f"{name} must have shape {expected}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


def load_compiled(directory: str | os.PathLike, *, certificate=None, compiler: str | None = None,
                  cflags: tuple[str, ...] = DEFAULT_CFLAGS) -> CompiledSwitch:
    """Compile an exported directory and load it; with ``certificate``, only if it deploys that certificate.

    Args:
        directory: what :func:`export_switch` (or ``toolbox export``) wrote.
        certificate: the :class:`~toolbox.conformal.Certificate` the caller expects, a path to its JSON, or None
            (no check).
        compiler: the C compiler (default ``$CC`` or ``cc``).
        cflags: compiler flags (:data:`DEFAULT_CFLAGS`).

    Returns:
        The :class:`CompiledSwitch`.

    Raises:
        ValueError: if the library's identity differs from the certificate's on any of :data:`COMPARED_FIELDS`;
            the message names both identities.
    """
    if certificate is not None and not hasattr(certificate, "value_hash"):
        from toolbox.conformal.certificate import Certificate

        certificate = Certificate.from_json(certificate)
    d = Path(directory)
    library = compile_library(d, compiler=compiler, cflags=cflags)
    header = (d / HEADER).read_text()
    dims = {}
    for key in ("STATE_DIM", "CONTROL_DIM"):
        token = f"#define TOOLBOX_SWITCH_{key} "
        line = next((ln for ln in header.splitlines() if ln.startswith(token)), None)
        if line is None:
            raise ValueError(f"{d / HEADER} has no {token.strip()}")
        dims[key] = int(line[len(token):])
    compiled = CompiledSwitch(library, dims["STATE_DIM"], dims["CONTROL_DIM"])
    if certificate is not None:
        different = compiled.identity.differences(certificate)
        if different:
            expected = {name: getattr(certificate, name) for name in COMPARED_FIELDS}
            found = {name: getattr(compiled.identity, name) for name in COMPARED_FIELDS}
            raise ValueError(
                f"the compiled filter in {d} deploys another certificate's identity (differs on "
                f"{', '.join(different)}): expected {expected}, the library's header says {found}")
    return compiled
