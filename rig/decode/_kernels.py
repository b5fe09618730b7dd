"""Small numba helpers shared by the decoder's kernels (inlined into them)."""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

__all__ = ["fast_atan2", "wrap_angle", "project_distorted", "TWO_PI", "PI", "stream_fill", "stream_copy",
           "store_fence", "trailing_zeros"]

PI = np.float32(math.pi)
TWO_PI = np.float32(2 * math.pi)
_HALF_PI = np.float32(math.pi / 2)
_TINY = np.float32(1e-30)
# atan(a) ~ a * poly(a^2) on [0, 1], weighted least-squares fit: max error 1.7e-6 rad.
_A0 = np.float32(0.9999772195249813)
_A1 = np.float32(-0.33262282376515856)
_A2 = np.float32(0.19354031319815296)
_A3 = np.float32(-0.1164262757908384)
_A4 = np.float32(0.052647097189462456)
_A5 = np.float32(-0.011719028829751225)


@numba.njit(inline="always", cache=True)
def project_distorted(x, y, z, rotation, translation, matrix, distortion):
    """A camera-frame point (mm) in a device at ``rotation`` (3, 3), ``translation`` (3,) (its frame
    ``rotation @ X + translation``) with the camera ``matrix`` (3, 3, skew included) and OpenCV's
    ``distortion`` (5,) k1 k2 p1 p2 k3: ``(u, v, depth)``, the distorted pixel and the point's depth in
    the device's frame (the pixel means nothing unless ``depth > 0``)."""
    xp = rotation[0, 0] * x + rotation[0, 1] * y + rotation[0, 2] * z + translation[0]
    yp = rotation[1, 0] * x + rotation[1, 1] * y + rotation[1, 2] * z + translation[1]
    zp = rotation[2, 0] * x + rotation[2, 1] * y + rotation[2, 2] * z + translation[2]
    xn = xp / zp
    yn = yp / zp
    k1, k2, p1, p2, k3 = distortion[0], distortion[1], distortion[2], distortion[3], distortion[4]
    r2 = xn * xn + yn * yn
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * rad + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * rad + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    return matrix[0, 0] * xd + matrix[0, 1] * yd + matrix[0, 2], matrix[1, 1] * yd + matrix[1, 2], zp


@numba.njit(inline="always", fastmath=True, cache=True)
def fast_atan2(y, x):
    """atan2 in float32 to 2e-6 rad, branch-free so that loops vectorize; result in [-pi, pi]."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    mn = min(ax, ay)
    a = mn / max(mx, _TINY)
    s = a * a
    r = (((((_A5 * s + _A4) * s + _A3) * s + _A2) * s + _A1) * s + _A0) * a
    r = _HALF_PI - r if ay > ax else r
    r = PI - r if x < 0 else r
    r = -r if y < 0 else r
    return r


@numba.njit(inline="always", fastmath=True, cache=True)
def wrap_angle(d):
    """Wrap an angle difference to [-pi, pi) (float32)."""
    return d - TWO_PI * math.floor(d / TWO_PI + np.float32(0.5))


# Non-temporal ("streaming") stores for the decoder's output arrays. A fresh output array is not in
# the cache: ordinary stores first read every line they write from memory (read for ownership),
# non-temporal stores write whole cache lines without reading them, at more than twice the speed
# for the outputs' NaN / 0 backgrounds. They pay only in long runs into one array: switching
# between arrays every few kB (row by row into five outputs) is as slow as ordinary stores, so
# the callers fill each array in one pass.
# The ``nontemporal`` hint is x86's MOVNT; other targets may store normally (same result).
_LINE = 64  # bytes, the cache line


@intrinsic
def _stream_line(typingctx, dst, index, value):
    """Store one 64-byte line of ``value`` at ``dst[index:]``; ``dst`` 1-D, that address 64-byte aligned
    (not bool: a bool array's view as uint8)."""
    if not isinstance(dst, types.Array) or isinstance(dst.dtype, types.Boolean):
        return None
    sig = types.void(dst, index, dst.dtype)

    def codegen(context, builder, signature, args):
        array, i, v = args
        aty = signature.args[0]
        data = context.make_array(aty)(context, builder, array).data
        element = context.get_value_type(aty.dtype)
        vector_type = ir.VectorType(element, _LINE // context.get_abi_sizeof(element))
        vector = ir.Constant(vector_type, ir.Undefined)
        for k in range(vector_type.count):
            vector = builder.insert_element(vector, v, ir.Constant(ir.IntType(32), k))
        store = builder.store(vector, builder.bitcast(builder.gep(data, [i]), vector_type.as_pointer()), align=_LINE)
        store.set_metadata("nontemporal", builder.module.add_metadata([ir.Constant(ir.IntType(32), 1)]))

    return sig, codegen


@intrinsic
def _stream_copy_line(typingctx, dst, index, src, src_index):
    """Copy 64 bytes from ``src[src_index:]`` (any alignment) to ``dst[index:]`` (64-byte aligned);
    1-D arrays of one dtype (not bool)."""
    if not (isinstance(dst, types.Array) and isinstance(src, types.Array) and dst.dtype == src.dtype) \
            or isinstance(dst.dtype, types.Boolean):
        return None
    sig = types.void(dst, index, src, src_index)

    def codegen(context, builder, signature, args):
        d, i, s, si = args
        dst_data = context.make_array(signature.args[0])(context, builder, d).data
        src_data = context.make_array(signature.args[2])(context, builder, s).data
        element = context.get_value_type(signature.args[0].dtype)
        vector_type = ir.VectorType(element, _LINE // context.get_abi_sizeof(element))
        vector = builder.load(builder.bitcast(builder.gep(src_data, [si]), vector_type.as_pointer()), align=1)
        store = builder.store(vector, builder.bitcast(builder.gep(dst_data, [i]), vector_type.as_pointer()),
                              align=_LINE)
        store.set_metadata("nontemporal", builder.module.add_metadata([ir.Constant(ir.IntType(32), 1)]))

    return sig, codegen


@intrinsic
def store_fence(typingctx):
    """Order the streaming stores before everything after (x86: MFENCE); call once after them."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")

    return sig, codegen


@numba.njit(inline="always", cache=True)
def _head(dst, start, n):
    """Elements of ``dst[start:]`` before the first 64-byte line boundary (all ``n`` if misaligned)."""
    size = dst.itemsize
    address = dst.ctypes.data + start * size
    if address % size != 0 or _LINE % size != 0:
        return n
    return min(((_LINE - address % _LINE) % _LINE) // size, n)


@numba.njit(inline="always", cache=True)
def stream_fill(dst, start, stop, value):
    """``dst[start:stop] = value`` (``dst`` 1-D contiguous), whole cache lines by streaming stores.

    Call :func:`store_fence` once after the last streaming store of a kernel."""
    per_line = _LINE // dst.itemsize
    k = start + _head(dst, start, stop - start)
    for m in range(start, k):
        dst[m] = value
    while k + per_line <= stop:
        _stream_line(dst, k, value)
        k += per_line
    for m in range(k, stop):
        dst[m] = value


@numba.njit(inline="always", cache=True)
def stream_copy(dst, start, src, src_start, n):
    """``dst[start:start + n] = src[src_start:src_start + n]`` (1-D contiguous, one dtype), by
    streaming stores as :func:`stream_fill`."""
    per_line = _LINE // dst.itemsize
    k = _head(dst, start, n)
    for m in range(k):
        dst[start + m] = src[src_start + m]
    while k + per_line <= n:
        _stream_copy_line(dst, start + k, src, src_start + k)
        k += per_line
    for m in range(k, n):
        dst[start + m] = src[src_start + m]


@intrinsic
def trailing_zeros(typingctx, value):
    """The number of trailing zero bits of an integer (its bit width for 0): LLVM's ``cttz``, one
    instruction (``tzcnt``) on x86."""
    if not isinstance(value, types.Integer):
        return None
    sig = value(value)

    def codegen(context, builder, signature, args):
        return builder.cttz(args[0], ir.Constant(ir.IntType(1), 0))

    return sig, codegen
