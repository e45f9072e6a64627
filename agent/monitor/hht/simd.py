"""Short fixed-width vector helpers for the EMD kernels, written as numba intrinsics.

LLVM's auto-vectoriser leaves some short fixed-width loops of :mod:`agent.monitor.hht.core` scalar
(eight stores through a position table, four or eight Horner evaluations of one cubic). These
helpers emit the lanes as one LLVM vector operation instead. The IR is target independent:
LLVM lowers an 8 x 64-bit vector to one AVX-512 register, two AVX2 registers or four SSE2
registers, so the kernels stay portable. Arguments are not bounds-checked: callers guarantee
that the slots they read or write exist (the kernels keep 8 entries of padding).
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

_LANES = 8
_I64 = ir.IntType(64)
_F64 = ir.DoubleType()


def _splat(builder, value, vty):
    """Vector of type ``vty`` with every lane equal to the scalar ``value``."""
    undef = ir.Constant(vty, ir.Undefined)
    v = builder.insert_element(undef, value, ir.Constant(ir.IntType(32), 0))
    mask = ir.Constant(ir.VectorType(ir.IntType(32), vty.count), [0] * vty.count)
    return builder.shuffle_vector(v, undef, mask)


def _int64(context, builder, sig, args, i):
    """Argument i as an int64 LLVM value."""
    return context.cast(builder, args[i], sig.args[i], types.int64)


def _contiguous(a, dtype) -> bool:
    """A 1-D C-contiguous array of ``dtype`` (what the lane pointers assume)."""
    return isinstance(a, types.Array) and a.ndim == 1 and a.layout == "C" and a.dtype == dtype


def _lanes_ptr(context, builder, sig, args, ary, index, vty):
    """Pointer to the lanes (type ``vty``) at args[ary][args[index]], a 1-D C array."""
    data = context.make_array(sig.args[ary])(context, builder, args[ary]).data
    p = builder.gep(data, [_int64(context, builder, sig, args, index)])
    return builder.bitcast(p, vty.as_pointer())


@intrinsic
def put8_offset(typingctx, dst, at, src, src_at, offset):
    """dst[at + q] = src[src_at + q] + offset for q = 0..7 (int64 arrays): one vector load,
    add and store."""
    ok = (
        _contiguous(dst, types.int64)
        and _contiguous(src, types.int64)
        and all(isinstance(a, types.Integer) for a in (at, src_at, offset))
    )
    if not ok:
        return None

    def codegen(context, builder, sig, args):
        vty = ir.VectorType(_I64, _LANES)
        ps = _lanes_ptr(context, builder, sig, args, 2, 3, vty)
        pd = _lanes_ptr(context, builder, sig, args, 0, 1, vty)
        vals = builder.load(ps, align=8)
        off = _splat(builder, _int64(context, builder, sig, args, 4), vty)
        builder.store(builder.add(vals, off), pd, align=8)
        return context.get_dummy_value()

    return types.void(dst, at, src, src_at, offset), codegen


def _horner_codegen(lanes: int, with_u0: bool):
    """Code generator of out[at + q] = c0 + u (c1 + u (c2 + u c3)), u = u0 + q (or u = q),
    q = 0..lanes-1: one vector Horner (three fused multiply-adds) and one store."""

    def codegen(context, builder, sig, args):
        vty = ir.VectorType(_F64, lanes)
        c0v, c1v, c2v, c3v = args[-4:]
        u = ir.Constant(vty, [float(q) for q in range(lanes)])
        if with_u0:
            u = builder.fadd(_splat(builder, args[2], vty), u)
        fnty = ir.FunctionType(vty, [vty, vty, vty])
        fma = cgutils.get_or_insert_function(builder.module, fnty, f"llvm.fma.v{lanes}f64")
        acc = _splat(builder, c3v, vty)
        for c in (c2v, c1v, c0v):
            acc = builder.call(fma, [u, acc, _splat(builder, c, vty)])
        builder.store(acc, _lanes_ptr(context, builder, sig, args, 0, 1, vty), align=8)
        return context.get_dummy_value()

    return codegen


def _horner_args_ok(out, at, floats) -> bool:
    return (
        _contiguous(out, types.float64)
        and isinstance(at, types.Integer)
        and all(isinstance(a, types.Float) for a in floats)
    )


@intrinsic
def horner8(typingctx, out, at, u0, c0, c1, c2, c3):
    """out[at + q] = c0 + u (c1 + u (c2 + u c3)) with u = u0 + q, q = 0..7 (float64): one
    vector Horner and one store."""
    if not _horner_args_ok(out, at, (u0, c0, c1, c2, c3)):
        return None
    return types.void(out, at, u0, c0, c1, c2, c3), _horner_codegen(8, True)


@intrinsic
def horner4(typingctx, out, at, c0, c1, c2, c3):
    """out[at + q] = c0 + q (c1 + q (c2 + q c3)) for q = 0..3 (float64): one 4-lane vector
    Horner and one store."""
    if not _horner_args_ok(out, at, (c0, c1, c2, c3)):
        return None
    return types.void(out, at, c0, c1, c2, c3), _horner_codegen(4, False)
