"""The C entry point of the in-links kernel (tvf_mesh.agents.inlinks): arrays by address (tables
``a``: addresses, ``d``: shapes), so a tick pays one ctypes call instead of numba's per-argument
dispatch. Imported on first use (compiled once on a fresh clone, then loaded from numba's cache)."""

# mypy: ignore-errors
# (nopython code, typed by numba: an intrinsic and a cfunc mypy cannot follow)
from __future__ import annotations

import numpy as np
from numba import carray, cfunc, types
from numba.core import cgutils
from numba.extending import intrinsic

from tvf_mesh.agents.inlinks_kernel import META, NG, NI, select, take, write_obs


@intrinsic
def vp(typingctx, addr):  # int64 -> void*
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return types.voidptr(addr), codegen


sig = types.int64(types.CPointer(types.uint8), types.CPointer(types.int64), types.int64, types.int64,
                  types.CPointer(types.int64), types.CPointer(types.int64), types.CPointer(types.float64),
                  types.int64)

@cfunc(sig, cache=True, nopython=True)
def receive(blob, meta, nmsg, start, a, d, f, now):
    """Messages start.. of the batch, then (f[3] != 0) the tick's selection at t = f[0]; returns
    the index of the first message not taken (nmsg: all taken)."""
    E, P, W, R, S, TAN = d[0], d[1], d[2], d[3], d[4], d[5]
    tmpl = carray(vp(a[0]), (S,), np.uint8)
    mask = carray(vp(a[1]), (S,), np.uint8)
    slots = carray(vp(a[2]), (d[6],), np.int64)
    sender = carray(vp(a[3]), (E,), np.int64)
    I = carray(vp(a[4]), (E, NI), np.int64)
    scratch = carray(vp(a[5]), (d[6],), np.uint64)
    PT = carray(vp(a[6]), (E, P), np.float64)
    PRX = carray(vp(a[7]), (E, P), np.int64)
    PSENT = carray(vp(a[8]), (E, P), np.int64)
    PWV = carray(vp(a[9]), (E, P, W), np.float64)
    AGERX = carray(vp(a[10]), (E, R), np.float64)
    G = carray(vp(a[11]), (NG,), np.int64)
    bl = carray(blob, (d[7],), np.uint8)
    mt = carray(meta, (nmsg * META,), np.int64)
    for q in range(start, nmsg):
        r = q * META
        if not take(bl, mt[r + 2], mt[r + 3], mt[r], mt[r + 1], mt[r + 4], tmpl, mask, slots, sender, I,
                    scratch, PT, PRX, PSENT, PWV, AGERX, G):
            return q
    if f[3] != 0.0:
        select(f[0], f[1], f[2], now, I, carray(vp(a[12]), (E,), np.float64), PT, PRX, PSENT, PWV,
               carray(vp(a[13]), (E, W), np.float64), carray(vp(a[14]), (E,), np.bool_),
               carray(vp(a[15]), (E,), np.float64), carray(vp(a[16]), (E, R), np.float64),
               carray(vp(a[17]), (E, R), np.int64), carray(vp(a[18]), (E, 2), np.float64),
               carray(vp(a[19]), (TAN,), np.int64), G)
    return nmsg



wsig = types.int64(types.CPointer(types.int64), types.CPointer(types.int64), types.int64, types.float64, types.int64)


@cfunc(wsig, cache=True, nopython=True)
def write(a, d, seq, t, sent):
    """inlinks_kernel.write_obs on the tables of a SampleWriter: 1 written, 0 refused."""
    S, nv = d[0], d[1]
    ok = write_obs(carray(vp(a[0]), (S,), np.uint8), carray(vp(a[1]), (nv,), np.int64),
                   carray(vp(a[2]), (nv - 5,), np.float64), carray(vp(a[3]), (2,), np.int64),
                   carray(vp(a[4]), (nv - 4,), np.float64), seq, t, sent)
    return 1 if ok else 0
