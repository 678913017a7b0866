"""Pure tensor maths of the KBM basis: per-joint functions by joint kind (:mod:`.joint_types`: revolute
or prismatic), tensor products, derivatives, subdivision of the control net onto joint boxes."""

from .half_angle import (
    half_angle_features,
    half_angle_features_derivative,
    half_angle_grid,
    half_angle_square_features,
    half_angle_square_features_derivative,
)
from .joint import (
    SPLINE_CENTRES,
    bezier_matrix,
    check_alpha,
    joint_basis,
    joint_basis_derivative,
    linear_init_points,
    spline_matrix,
    trig_features,
    trig_features_derivative,
)
from .joint_types import (
    JOINT_TYPES,
    bernstein_matrix,
    check_joint_types,
    check_stroke,
    joint_features,
    joint_features_derivative,
    joint_type_matrices,
    prismatic_mask,
)
from .subdivision import (
    bisect_control_points,
    bisection_matrices,
    interval_matrices,
    subdivide_control_points,
    subdivide_control_points_naive,
)
from .tensor import (
    contract,
    contract_with_jacobian,
    kron_apply,
    split_point,
    tensor_product_row_derivatives,
    tensor_product_rows,
)

__all__ = [
    "SPLINE_CENTRES",
    "bezier_matrix",
    "check_alpha",
    "joint_basis",
    "joint_basis_derivative",
    "linear_init_points",
    "spline_matrix",
    "trig_features",
    "trig_features_derivative",
    "JOINT_TYPES",
    "bernstein_matrix",
    "check_joint_types",
    "check_stroke",
    "joint_features",
    "joint_features_derivative",
    "joint_type_matrices",
    "prismatic_mask",
    "half_angle_features",
    "half_angle_features_derivative",
    "half_angle_square_features",
    "half_angle_square_features_derivative",
    "half_angle_grid",
    "contract",
    "contract_with_jacobian",
    "kron_apply",
    "tensor_product_rows",
    "tensor_product_row_derivatives",
    "split_point",
    "interval_matrices",
    "subdivide_control_points",
    "subdivide_control_points_naive",
    "bisection_matrices",
    "bisect_control_points",
]
