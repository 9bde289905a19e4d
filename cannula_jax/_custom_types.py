"""Array type aliases with named dimensions, shared by the whole package."""

from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree

Scalar = Float[Array, ""]
ScalarLike = Float[ArrayLike, ""]
BoolScalar = Bool[Array, ""]
IntScalar = Int[Array, ""]
TubeVector = Float[Array, " tubes"]
TubeVectorLike = Float[ArrayLike, " tubes"]

__all__ = [
    "Array",
    "ArrayLike",
    "Bool",
    "BoolScalar",
    "Float",
    "Int",
    "PyTree",
    "IntScalar",
    "Scalar",
    "ScalarLike",
    "TubeVector",
    "TubeVectorLike",
]
