"""Shape-carrying type aliases shared by the whole package."""

from jaxtyping import Array, ArrayLike, Bool, Float

Scalar = Float[Array, ""]
Vec2 = Float[Array, "2"]
Vec3 = Float[Array, "3"]
Points2 = Float[Array, "*batch 2"]
Points3 = Float[Array, "*batch 3"]
Mat3 = Float[Array, "3 3"]
Mat4 = Float[Array, "*batch 4 4"]
Mask = Bool[Array, "*batch"]

__all__ = [
    "Array",
    "ArrayLike",
    "Bool",
    "Float",
    "Mask",
    "Mat3",
    "Mat4",
    "Points2",
    "Points3",
    "Scalar",
    "Vec2",
    "Vec3",
]
