"""The packed imagination step with its elementwise work in C (``planner.kernel = "native"``).

At the ``cpu`` preset's widths (64) a fused eager step (:func:`~wmrmoe_ray.core.imagination.fused_step`)
spends about three quarters of its time outside its matrix products: six LayerNorms and five SiLUs,
the GRU's gates, the categorical draw and the heads' softmaxes, each a separate torch operator
with its own pass over memory (docs/PLANNER.md "Where one floor step goes"). This step keeps the
matrix products torch's and does the work between them in :file:`native/step.c`, one pass over
each row per stage: LayerNorm with SiLU, the GRU's gates, the draw with the ``embedding_bag`` sum of
the drawn classes' rows, the heads' read-out. It computes the same values as the eager step to
float32 rounding, from the same uniform numbers (``tests/test_planner_kernels.py``).

The C file is compiled on first use with the system's C compiler (``$CC``, else ``cc``) into a cache
directory (``$WMRMOE_NATIVE_CACHE``, else ``~/.cache/wmrmoe_ray/native``), keyed by the source's hash,
and loaded with :mod:`ctypes`: no build step at install. Where it cannot be used (no compiler, a CPU
without AVX2, float64 or non-CPU tensors, a model shape the C file does not cover) :func:`native_lib`
says why and the planner takes the eager fused step, which gives the same plans.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

import torch
from torch.nn import functional as F

from wmrmoe_ray.core.step_types import ImagStep, StepSpec, StepWeights

SOURCE = Path(__file__).with_name("native") / "step.c"
FLAGS = (
    "-O3", "-mavx2", "-mfma", "-fPIC", "-shared",
    # finite, sign-of-zero-blind float maths lets the compiler use vector min/max for the clamps
    "-fno-math-errno", "-fno-trapping-math", "-ffinite-math-only", "-fno-signed-zeros",
)  # fmt: skip
_I64, _F32, _P = ctypes.c_int64, ctypes.c_float, ctypes.c_void_p


class NativeUnavailable(RuntimeError):
    """The C step cannot be built or loaded here (the message says why)."""


def _cache_dir() -> Path:
    env = os.environ.get("WMRMOE_NATIVE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "wmrmoe_ray" / "native"


def _compile(out: Path) -> None:
    cc = os.environ.get("CC", "cc")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        proc = subprocess.run([cc, *FLAGS, str(SOURCE), "-o", tmp], capture_output=True, text=True)
    except OSError as exc:
        os.unlink(tmp)
        raise NativeUnavailable(f"no C compiler ({cc}: {exc}); set CC or install gcc") from None
    if proc.returncode != 0:
        os.unlink(tmp)
        raise NativeUnavailable(f"{cc} failed on {SOURCE.name}: {proc.stderr.strip()[:400]}")
    os.replace(tmp, out)  # atomic: a concurrent process sees the old file or the whole new one


def _declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    lib.ln_silu.argtypes = [_P, _I64, _P, _I64, _I64, ctypes.c_int, _P, _P, _F32]
    lib.gru_gates.argtypes = [_P, _P, _P, _I64, ctypes.c_int, _P, _P, _F32]
    lib.draw_gather.argtypes = [_P, _P, _P, _P, _P, _I64, ctypes.c_int, ctypes.c_int, ctypes.c_int, _F32]
    lib.heads_readout.argtypes = [_P, _P, _I64, _P, _I64, _P, _P, _P, _P, _P, _P, _I64, ctypes.c_int]
    for f in (lib.ln_silu, lib.gru_gates, lib.draw_gather, lib.heads_readout):
        f.restype = None
    return lib


@functools.lru_cache(maxsize=1)
def _build() -> ctypes.CDLL | NativeUnavailable:
    """The compiled C step, or why there is none (cached either way: a process tries once)."""
    if torch.backends.cpu.get_cpu_capability() not in ("AVX2", "AVX512"):
        return NativeUnavailable(f"the CPU has {torch.backends.cpu.get_cpu_capability()}, not AVX2")
    digest = hashlib.sha256(SOURCE.read_bytes() + " ".join(FLAGS).encode()).hexdigest()[:16]
    path = _cache_dir() / f"step-{digest}.so"
    try:
        if not path.exists():
            _compile(path)
            for old in path.parent.glob("step-*.so"):  # earlier sources' builds (a loaded one stays mapped)
                if old != path:
                    old.unlink(missing_ok=True)
        return _declare(ctypes.CDLL(str(path)))
    except NativeUnavailable as exc:
        return exc
    except OSError as exc:
        return NativeUnavailable(f"cannot build or load {path}: {exc}; delete it to rebuild")


def native_lib() -> ctypes.CDLL:
    """The compiled C step (built on first use); raises :class:`NativeUnavailable` with the reason."""
    lib = _build()
    if isinstance(lib, NativeUnavailable):
        raise lib
    return lib


def unsupported(weights: StepWeights, spec: StepSpec) -> str | None:
    """Why the C step does not cover this packed model (None where it does)."""
    t = weights.table
    if t.device.type != "cpu" or t.dtype != torch.float32:
        return f"{t.dtype} on {t.device.type} (the C step is float32 on CPU)"
    if spec.head_layers != 1:
        return f"head_layers={spec.head_layers} (the C step covers 1)"
    D = weights.gru_w.shape[1] // 3
    if (
        D > 1024
        or spec.groups * spec.classes > 4096
        or spec.groups > 512
        or weights.reward_values.shape[0] > 1024
    ):
        return "deter > 1024, groups x classes > 4096, groups > 512 or bins > 1024"
    return None


def pad_outputs(head_out: tuple, multiple: int = 8) -> tuple:
    """The reward and cost heads' output layers with zero columns up to a multiple of ``multiple``
    bins (a 63-wide product runs at about half the speed of a 64-wide one); the read-out ignores them."""
    padded = []
    for w, b in head_out[:2]:
        extra = -w.shape[1] % multiple
        padded.append((F.pad(w, (0, extra)), F.pad(b, (0, extra))))
    return (*padded, *head_out[2:])


def _p(t: torch.Tensor) -> int:
    return t.data_ptr()


def _ln_silu(lib: ctypes.CDLL, x: torch.Tensor, out: torch.Tensor, ln: tuple, eps: float) -> None:
    lib.ln_silu(_p(x), x.stride(0), _p(out), out.stride(0), x.shape[0], x.shape[1], _p(ln[0]), _p(ln[1]), eps)


def native_step(
    weights: StepWeights,
    spec: StepSpec,
    heads_w: torch.Tensor,
    deter: torch.Tensor,
    z_in: torch.Tensor,
    action: torch.Tensor,
    u: torch.Tensor | None,
) -> ImagStep:
    """:func:`~wmrmoe_ray.core.imagination.fused_step` with its elementwise work in C.

    ``heads_w (deter, 3 head_hidden)``: the three heads' first layers on ``h``, side by side.
    """
    lib, w = native_lib(), weights
    R, D, Hd, k = deter.shape[0], deter.shape[1], spec.hidden, spec.head_hidden
    deter = deter.contiguous()
    cat = torch.empty(R, Hd + D)
    x = torch.addmm(z_in, action, w.in_w_action)
    _ln_silu(lib, x, cat, w.in_ln, spec.eps_in)
    cat[:, Hd:].copy_(deter)
    parts = cat @ w.gru_w
    h = torch.empty(R, D)
    lib.gru_gates(_p(parts), _p(deter), _p(h), R, D, _p(w.gru_ln[0]), _p(w.gru_ln[1]), spec.eps_gru)
    y = h
    for lw, lb, lnw, lnb, eps in w.prior_body:
        y = torch.addmm(lb, y, lw)
        _ln_silu(lib, y, y, (lnw, lnb), eps)
    logits = torch.addmm(w.prior_out[1], y, w.prior_out[0])
    index = torch.empty(R, spec.groups, dtype=torch.long)
    gathered = torch.empty(R, w.table.shape[1])
    uu = None if u is None else _p(u.contiguous())
    lib.draw_gather(
        _p(logits),
        uu,
        _p(index),
        _p(w.table),
        _p(gathered),
        R,
        spec.groups,
        spec.classes,
        w.table.shape[1],
        spec.unimix,
    )
    hh = torch.addmm(gathered[:, Hd:], h, heads_w)  # (R, 3 k)
    outs = []
    for i in range(3):
        yi = hh[:, i * k : (i + 1) * k]
        _ln_silu(lib, yi, yi, w.heads_ln[i], spec.eps_heads)
        outs.append(torch.addmm(w.head_out[i][1], yi, w.head_out[i][0]))
    reward, cost, cont = torch.empty(R), torch.empty(R), torch.empty(R)
    rl, cl, kl = outs
    lib.heads_readout(
        _p(rl), _p(cl), rl.stride(0), _p(kl), kl.stride(0), _p(w.reward_values), _p(w.cost_values),
        _p(w.cost_shift), _p(reward), _p(cost), _p(cont), R, w.reward_values.shape[0],
    )  # fmt: skip
    return ImagStep(h, index, gathered[:, :Hd], reward, cost, cont)
