"""exp(-x) for the compiled Kriging predictors, written so that loops calling it vectorise.

One job: :func:`_expneg`, a branch-free scalar exp(-x) that numba inlines into the predictors'
loops (:mod:`kneesim.surrogate.kriging_packed`), its array form :func:`fast_expneg` (what the
tests check against np.exp), and the fast-math flags both use.
"""
from __future__ import annotations

import math

from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["fast_expneg"]

# Why exp is written by hand: the one-point predictor costs one exp per training point
# (n ~ 600 per output, ~3700 per surrogate load evaluation). numba calls libm's scalar exp,
# which LLVM cannot vectorise, and the llvmlite build here has no SVML (Intel's vector maths
# library) to substitute, so a loop of math.exp does not vectorise. The exp below is plain
# arithmetic on arrays (Cody-Waite range reduction, a degree-10 polynomial, 2^k assembled in
# the exponent bits), which LLVM vectorises (AVX2/AVX-512); timings in docs/performance.md. Max
# relative error vs np.exp ~4e-16 over [-700, 0] (tested to <= 1e-14).
_LOG2E = 1.4426950408889634  # 1 / ln 2
# ln 2 split so that k * _LN2_HI is exact for |k| < 2^11 (fdlibm's constants)
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
# Adding 1.5 * 2^52 rounds a double |v| < 2^51 to the nearest integer k, which then sits in
# the low mantissa bits: bits(v + M) - bits(M) = k.
_ROUND_MAGIC = 6755399441055744.0
_ROUND_MAGIC_BITS = 0x4338000000000000  # bits of _ROUND_MAGIC, as int64
_EXP_MAX_ARG = 700.0  # clamp of exp(-x): exp(-700) ~ 1e-304 is normal, 2^k representable
# e^r on |r| <= ln2/2: the near-minimax polynomial of degree 10 (Chebyshev fit of
# ``mpmath.chebyfit(mpmath.exp, [-ln2/2, ln2/2], 11)`` at 40 digits, error 2.2e-16), highest
# degree first for Horner; the Taylor polynomial needs degree 12 for the same error (2e-16):
# two multiply-adds more per kernel point, ~5-8 % of a Kriging pass (docs/performance.md).
_EXP_POLY = (2.7626357241447223e-07, 2.764018079620985e-06, 2.4801504346997686e-05, 0.00019841170270440067,
             0.0013888888932488599, 0.008333333385667782, 0.04166666666657314, 0.16666666666554406,
             0.5000000000000006, 1.0000000000000067, 1.0)
_C10, _C9, _C8, _C7, _C6, _C5, _C4, _C3, _C2, _C1, _C0 = _EXP_POLY

# Fast-math flags: reassoc/contract let LLVM vectorise the reductions and fuse multiply-adds.
# _expneg must NOT get reassoc: it would fold (v + M) - M into v and break the rounding. Flags
# are per instruction in LLVM, so _expneg keeps its own when inlined into a reassoc loop.
_FASTMATH = {"reassoc", "contract", "arcp", "nsz"}
_FASTMATH_EXP = {"contract", "nsz"}


@intrinsic
def _float_bits(typingctx, value):
    """The int64 with the same 64 bits as the float64 ``value`` (LLVM bitcast: vectorisable,
    unlike a round trip through a one-element array view)."""
    if value != types.float64:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return types.int64(types.float64), codegen


@intrinsic
def _bits_float(typingctx, bits):
    """The float64 with the same 64 bits as the int64 ``bits``."""
    if bits != types.int64:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen


@njit(cache=True, fastmath=_FASTMATH_EXP)
def _expneg(x):
    """exp(-x) for float64 x, branch-free so that loops calling it vectorise: with
    a = -min(x, 700) = k ln2 + r, |r| <= ln2/2, exp(a) = 2^k e^r; 2^k is built in the exponent
    bits. x > 700 gives exp(-700) (~1e-304, where the clamp keeps 2^k normal); NaN gives NaN."""
    a = -min(x, _EXP_MAX_ARG)
    t = a * _LOG2E + _ROUND_MAGIC
    kf = t - _ROUND_MAGIC  # k = round(a / ln2), exactly
    r = (a - kf * _LN2_HI) - kf * _LN2_LO
    p = _C10
    p = p * r + _C9
    p = p * r + _C8
    p = p * r + _C7
    p = p * r + _C6
    p = p * r + _C5
    p = p * r + _C4
    p = p * r + _C3
    p = p * r + _C2
    p = p * r + _C1
    p = p * r + _C0
    # bits(t) - bits(M) = k; 2^k has the biased exponent k + 1023 and a zero mantissa
    return p * _bits_float((_float_bits(t) - (_ROUND_MAGIC_BITS - 1023)) << 52)


@njit(cache=True, fastmath=_FASTMATH)
def fast_expneg(arg, out):
    """out[i] = exp(-arg[i]) for arg (n,) float64 (see _expneg: args > 700 give exp(-700)).
    The predictors call the scalar form inline; this array form is what the tests check."""
    for i in range(arg.shape[0]):
        out[i] = _expneg(arg[i])
