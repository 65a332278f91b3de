"""Short SIMD updates of contiguous float64 spans, and a cache prefetch hint, for numba kernels.

Why: numba runs no SLP vectorizer (``NUMBA_SLP_VECTORIZE=0`` by default since numba#8705,
a miscompilation), so a fixed run of scalar updates such as ``row[q] += p * values[q]``,
q < 15, stays scalar code: one load, multiply, add and store per element, and the
coarse-graining deposit is bound by that instruction count. The intrinsics below emit the
same operations on LLVM vectors of 8, 4, 2 and 1 lanes instead.

Each lane performs exactly the scalar operation (``fmul`` then ``fadd``/``fsub``, IEEE
double, no fast-math flags, so no contraction to a fused multiply-add); results are
therefore bit-identical to the scalar loop, element by element and in the same order of
accumulation (tests/test_simd.py).

The span is ``array.flat[start : start + len(values)]`` of a C-contiguous float64 array of
any rank; ``values`` is a homogeneous tuple of floats (registers, not an array: nothing is
allocated). There is no bounds check: callers index within the array.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["add_scaled", "subtract_scaled", "add_values", "subtract_values", "take_and_clear", "take_and_add", "prefetch"]

_DOUBLE = ir.DoubleType()
_I64 = ir.IntType(64)
_I32 = ir.IntType(32)


def _chunks(count: int):
    """(offset, lanes) covering ``range(count)`` with 8, 4, 2 and 1-lane pieces."""
    offset = 0
    for lanes in (8, 4, 2, 1):
        while count - offset >= lanes:
            yield offset, lanes
            offset += lanes


def _is_contiguous_float_array(array) -> bool:
    return (isinstance(array, types.Array) and array.dtype == types.float64
            and array.layout == "C")


def _is_float_tuple(values) -> bool:
    return (isinstance(values, types.UniTuple) and values.dtype == types.float64
            and len(values) > 0)


def _splat(builder, vector_type, scalar):
    vector = ir.Constant(vector_type, ir.Undefined)
    for lane in range(vector_type.count):
        vector = builder.insert_element(vector, scalar, ir.Constant(_I32, lane))
    return vector


def _update(builder, base, elements, scale, subtract):
    """base[q] = base[q] ± (scale *) elements[q], in vector pieces."""
    for offset, lanes in _chunks(len(elements)):
        pointer = builder.gep(base, [ir.Constant(_I64, offset)])
        if lanes == 1:
            value = elements[offset]
        else:
            vector_type = ir.VectorType(_DOUBLE, lanes)
            pointer = builder.bitcast(pointer, vector_type.as_pointer())
            value = ir.Constant(vector_type, ir.Undefined)
            for lane in range(lanes):
                value = builder.insert_element(value, elements[offset + lane],
                                               ir.Constant(_I32, lane))
        if scale is not None:
            value = builder.fmul(scale if lanes == 1 else _splat(builder, value.type, scale),
                                 value)
        old = builder.load(pointer, align=8)
        builder.store(builder.fsub(old, value) if subtract else builder.fadd(old, value),
                      pointer, align=8)


def _span(context, builder, array_type, array, start):
    data = context.make_array(array_type)(context, builder, array).data
    return builder.gep(data, [start])


def _scaled_update(subtract: bool):
    def scaled_update(typingctx, array, start, scale, values):
        if not (_is_contiguous_float_array(array) and isinstance(start, types.Integer)
                and isinstance(scale, (types.Float, types.Integer)) and _is_float_tuple(values)):
            return None

        def codegen(context, builder, signature, args):
            base = _span(context, builder, signature.args[0], args[0],
                         context.cast(builder, args[1], signature.args[1], types.intp))
            scale_value = context.cast(builder, args[2], signature.args[2], types.float64)
            elements = [builder.extract_value(args[3], q) for q in range(len(values))]
            _update(builder, base, elements, scale_value, subtract)
            return context.get_dummy_value()

        return types.void(array, start, scale, values), codegen

    scaled_update.__name__ = "subtract_scaled" if subtract else "add_scaled"
    return scaled_update


def _plain_update(subtract: bool):
    def plain_update(typingctx, array, start, values):
        if not (_is_contiguous_float_array(array) and isinstance(start, types.Integer)
                and _is_float_tuple(values)):
            return None

        def codegen(context, builder, signature, args):
            base = _span(context, builder, signature.args[0], args[0],
                         context.cast(builder, args[1], signature.args[1], types.intp))
            elements = [builder.extract_value(args[2], q) for q in range(len(values))]
            _update(builder, base, elements, None, subtract)
            return context.get_dummy_value()

        return types.void(array, start, values), codegen

    plain_update.__name__ = "subtract_values" if subtract else "add_values"
    return plain_update


add_scaled = intrinsic(_scaled_update(False))
add_scaled.__doc__ = """``array.flat[start + q] += scale * values[q]`` for every q (vector pieces)."""
subtract_scaled = intrinsic(_scaled_update(True))
subtract_scaled.__doc__ = """``array.flat[start + q] -= scale * values[q]`` for every q."""
add_values = intrinsic(_plain_update(False))
add_values.__doc__ = """``array.flat[start + q] += values[q]`` for every q."""
subtract_values = intrinsic(_plain_update(True))
subtract_values.__doc__ = """``array.flat[start + q] -= values[q]`` for every q."""


def _take(context, builder, array_type, array, start, k, addend):
    """Load ``array.flat[start:start + k]``, zero it, return (addend + values, any non-zero)."""
    base = _span(context, builder, array_type, array, start)
    zero = ir.Constant(_DOUBLE, 0.0)
    values = context.get_constant_undef(types.UniTuple(types.float64, k))
    any_nonzero = ir.Constant(ir.IntType(1), 0)
    # element-wise IR: LLVM merges the adjacent loads, stores and compares
    for q in range(k):
        pointer = builder.gep(base, [ir.Constant(_I64, q)])
        value = builder.fadd(addend[q], builder.load(pointer, align=8))
        builder.store(zero, pointer, align=8)
        any_nonzero = builder.or_(any_nonzero, builder.fcmp_unordered("!=", value, zero))
        values = builder.insert_value(values, value, q)
    return values, any_nonzero


@intrinsic
def take_and_clear(typingctx, array, start, count):
    """``(values, any_nonzero)``: the tuple ``0.0 + array.flat[start:start + count]`` (``count``
    a compile-time constant), and whether any of them is non-zero (or NaN); the span is set
    to zero. ``0.0 + x`` is what a sum started at 0.0 gives (−0.0 becomes +0.0)."""
    if not (_is_contiguous_float_array(array) and isinstance(start, types.Integer)
            and isinstance(count, types.IntegerLiteral) and count.literal_value > 0):
        return None
    k = count.literal_value
    values_type = types.UniTuple(types.float64, k)

    def codegen(context, builder, signature, args):
        start_value = context.cast(builder, args[1], signature.args[1], types.intp)
        values, any_nonzero = _take(context, builder, signature.args[0], args[0], start_value, k,
                                    [ir.Constant(_DOUBLE, 0.0)] * k)
        return context.make_tuple(builder, signature.return_type, [values, any_nonzero])

    return types.Tuple((values_type, types.boolean))(array, start, count), codegen


@intrinsic
def take_and_add(typingctx, array, start, values):
    """``(values + array.flat[start:start + k], any_nonzero)`` element-wise for a k-tuple
    ``values`` (the next term of a running sum), whether any sum is non-zero (or NaN); the
    span is set to zero."""
    if not (_is_contiguous_float_array(array) and isinstance(start, types.Integer)
            and _is_float_tuple(values)):
        return None
    k = len(values)

    def codegen(context, builder, signature, args):
        start_value = context.cast(builder, args[1], signature.args[1], types.intp)
        addend = [builder.extract_value(args[2], q) for q in range(k)]
        total, any_nonzero = _take(context, builder, signature.args[0], args[0], start_value, k, addend)
        return context.make_tuple(builder, signature.return_type, [total, any_nonzero])

    return types.Tuple((values, types.boolean))(array, start, values), codegen


@intrinsic
def prefetch(typingctx, array, start, count):
    """Hint the cache lines of ``array.flat[start:start + count]`` into the cache for writing
    (LLVM ``prefetch``; ``prefetchw`` on x86, nothing where unsupported). A hint only: it
    changes no value and never faults, whatever the indices."""
    if not (isinstance(array, types.Array) and array.layout == "C" and isinstance(start, types.Integer)
            and isinstance(count, types.Integer)):
        return None

    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        itemsize = context.get_abi_sizeof(data.type.pointee)
        start_value = context.cast(builder, args[1], signature.args[1], types.intp)
        count_value = context.cast(builder, args[2], signature.args[2], types.intp)
        bytes_pointer = ir.IntType(8).as_pointer()
        first = builder.bitcast(builder.gep(data, [start_value]), bytes_pointer)
        n_bytes = builder.mul(count_value, ir.Constant(_I64, itemsize))
        function = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [bytes_pointer, _I32, _I32, _I32]), "llvm.prefetch.p0i8")
        # (write, high temporal locality, data cache) for every 64-byte line of the span
        with cgutils.for_range_slice(builder, ir.Constant(_I64, 0), n_bytes, ir.Constant(_I64, 64)) as (offset, _):
            builder.call(function, [builder.gep(first, [offset]), ir.Constant(_I32, 1), ir.Constant(_I32, 3),
                                    ir.Constant(_I32, 1)])
        return context.get_dummy_value()

    return types.void(array, start, count), codegen
