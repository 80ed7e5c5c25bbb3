//! Rotations as BVH files, the model and the wire protocol see them: intrinsic
//! Euler angles in any axis order (BVH channel order, so `ZXY` means
//! R = Rz·Rx·Ry), rotation matrices, unit quaternions and rotation vectors
//! (axis × angle, radians), plus the rule that keeps rotation vectors continuous
//! from frame to frame.

use std::f64::consts::TAU;
use std::fmt;

use glam::{DMat3, DQuat, DVec3};

/// A coordinate axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }

    /// The matrix of a rotation by `angle` radians about this axis.
    pub fn rotation(self, angle: f64) -> DMat3 {
        match self {
            Axis::X => DMat3::from_rotation_x(angle),
            Axis::Y => DMat3::from_rotation_y(angle),
            Axis::Z => DMat3::from_rotation_z(angle),
        }
    }

    pub fn letter(self) -> char {
        ['X', 'Y', 'Z'][self.index()]
    }
}

/// The order of three distinct axes of an intrinsic Euler rotation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct EulerOrder([Axis; 3]);

impl EulerOrder {
    /// The order of the GENEA 2022 skeleton.
    pub const ZXY: EulerOrder = EulerOrder([Axis::Z, Axis::X, Axis::Y]);

    /// Builds an order from three distinct axes; `None` if any repeats.
    pub fn new(axes: [Axis; 3]) -> Option<Self> {
        let distinct = axes[0] != axes[1] && axes[1] != axes[2] && axes[0] != axes[2];
        distinct.then_some(Self(axes))
    }

    pub fn axes(self) -> [Axis; 3] {
        self.0
    }

    /// R = R_a(angles[0]) · R_b(angles[1]) · R_c(angles[2]) for order `abc`.
    pub fn to_matrix(self, angles: [f64; 3]) -> DMat3 {
        let [a, b, c] = self.0;
        a.rotation(angles[0]) * b.rotation(angles[1]) * c.rotation(angles[2])
    }

    /// The angles (radians) of `m` in this order. The middle angle lies in
    /// [-π/2, π/2]; at gimbal lock (middle angle ±π/2) the last angle is 0 and
    /// the first carries the whole remaining rotation.
    pub fn from_matrix(self, m: &DMat3) -> [f64; 3] {
        let [i, j, k] = self.0.map(Axis::index);
        // Even permutations of XYZ flip the signs of the off-diagonal terms.
        let sign = if j == (i + 1) % 3 { 1.0 } else { -1.0 };
        let at = |row: usize, col: usize| m.col(col)[row];
        let middle = (sign * at(i, k)).clamp(-1.0, 1.0).asin();
        let last = if middle.cos() > 1e-9 {
            (-sign * at(i, j)).atan2(at(i, i))
        } else {
            0.0
        };
        // Solving the first angle from what remains is exact in every case,
        // gimbal lock included.
        let [_, b, c] = self.0;
        let first_only = *m * (b.rotation(middle) * c.rotation(last)).transpose();
        let (p, q) = ((i + 1) % 3, (i + 2) % 3);
        let first = first_only.col(p)[q].atan2(first_only.col(p)[p]);
        [first, middle, last]
    }
}

impl fmt::Display for EulerOrder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let [a, b, c] = self.0.map(Axis::letter);
        write!(f, "{a}{b}{c}")
    }
}

/// The rotation vector (axis × angle, angle in [0, π]) of a rotation matrix.
pub fn matrix_to_rotvec(m: &DMat3) -> DVec3 {
    quat_to_rotvec(DQuat::from_mat3(m))
}

/// The rotation vector of a unit quaternion, angle in [0, π].
pub fn quat_to_rotvec(q: DQuat) -> DVec3 {
    let q = if q.w < 0.0 { -q } else { q }.normalize();
    let sin_half = q.xyz().length();
    if sin_half < 1e-12 {
        // Small angles: the vector part is half the rotation vector.
        return 2.0 * q.xyz();
    }
    let angle = 2.0 * sin_half.atan2(q.w);
    q.xyz() * (angle / sin_half)
}

pub fn rotvec_to_quat(v: DVec3) -> DQuat {
    DQuat::from_scaled_axis(v)
}

pub fn rotvec_to_matrix(v: DVec3) -> DMat3 {
    DMat3::from_quat(rotvec_to_quat(v))
}

/// Of all rotation vectors that describe the same rotation as `v`
/// (v + 2πk·v̂ for integer k), the one closest to `previous`. Applied frame by
/// frame, this keeps a joint's rotation vector free of jumps at angle π.
pub fn continuous_rotvec(v: DVec3, previous: DVec3) -> DVec3 {
    let angle = v.length();
    if angle < 1e-12 {
        return v;
    }
    let axis = v / angle;
    let along_previous = previous.dot(axis);
    let turns = ((along_previous - angle) / TAU).round();
    axis * (angle + TAU * turns)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    /// Wraps an angle into (-π, π].
    fn wrap_angle(angle: f64) -> f64 {
        let wrapped = (angle + PI).rem_euclid(TAU) - PI;
        if wrapped == -PI { PI } else { wrapped }
    }

    const ALL_ORDERS: [[Axis; 3]; 6] = [
        [Axis::X, Axis::Y, Axis::Z],
        [Axis::X, Axis::Z, Axis::Y],
        [Axis::Y, Axis::X, Axis::Z],
        [Axis::Y, Axis::Z, Axis::X],
        [Axis::Z, Axis::X, Axis::Y],
        [Axis::Z, Axis::Y, Axis::X],
    ];

    fn max_abs_diff(a: &DMat3, b: &DMat3) -> f64 {
        (*a - *b)
            .to_cols_array()
            .iter()
            .fold(0.0, |m, x| m.max(x.abs()))
    }

    #[test]
    fn zxy_is_z_then_x_then_y_intrinsic() {
        let m = EulerOrder::ZXY.to_matrix([0.3, -0.2, 0.9]);
        let expected = DMat3::from_rotation_z(0.3)
            * DMat3::from_rotation_x(-0.2)
            * DMat3::from_rotation_y(0.9);
        assert!(max_abs_diff(&m, &expected) < 1e-15);
    }

    #[test]
    fn gimbal_lock_still_reproduces_the_matrix() {
        for axes in ALL_ORDERS {
            let order = EulerOrder::new(axes).unwrap();
            for middle in [PI / 2.0, -PI / 2.0] {
                let m = order.to_matrix([0.7, middle, -0.4]);
                let back = order.to_matrix(order.from_matrix(&m));
                assert!(max_abs_diff(&m, &back) < 1e-9, "{order} {middle}");
            }
        }
    }

    #[test]
    fn continuity_picks_the_equivalent_vector_nearest_the_previous_one() {
        let axis = DVec3::new(0.0, 0.0, 1.0);
        // Just past π the canonical vector flips to the other side.
        let previous = axis * (PI - 0.01);
        let canonical = matrix_to_rotvec(&DMat3::from_rotation_z(PI + 0.01));
        assert!(canonical.z < 0.0);
        let kept = continuous_rotvec(canonical, previous);
        assert!((kept - axis * (PI + 0.01)).length() < 1e-9, "{kept}");
        assert!(max_abs_diff(&rotvec_to_matrix(kept), &rotvec_to_matrix(canonical)) < 1e-12);
    }

    #[test]
    fn wrap_angle_lands_in_half_open_range() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-15);
        assert!((wrap_angle(TAU + 0.25) - 0.25).abs() < 1e-12);
    }

    proptest! {
        #[test]
        fn euler_rotvec_euler_is_identity_away_from_gimbal_lock(
            order_index in 0usize..6,
            a in -PI + 1e-6..PI - 1e-6,
            b in -PI / 2.0 + 1e-3..PI / 2.0 - 1e-3,
            c in -PI + 1e-6..PI - 1e-6,
        ) {
            let order = EulerOrder::new(ALL_ORDERS[order_index]).unwrap();
            let rotvec = matrix_to_rotvec(&order.to_matrix([a, b, c]));
            let back = order.from_matrix(&rotvec_to_matrix(rotvec));
            for (x, y) in [a, b, c].iter().zip(back) {
                prop_assert!(wrap_angle(x - y).abs() < 1e-9, "{order}: {:?} -> {:?}", [a, b, c], back);
            }
        }

        #[test]
        fn matrices_agree_everywhere(
            order_index in 0usize..6,
            a in -4.0 * PI..4.0 * PI,
            b in -4.0 * PI..4.0 * PI,
            c in -4.0 * PI..4.0 * PI,
        ) {
            let order = EulerOrder::new(ALL_ORDERS[order_index]).unwrap();
            let m = order.to_matrix([a, b, c]);
            let via_rotvec = rotvec_to_matrix(matrix_to_rotvec(&m));
            let via_euler = order.to_matrix(order.from_matrix(&m));
            prop_assert!(max_abs_diff(&m, &via_rotvec) < 1e-9);
            prop_assert!(max_abs_diff(&m, &via_euler) < 1e-9);
        }

        #[test]
        fn quaternions_and_rotation_vectors_round_trip(
            x in -3.0..3.0f64, y in -3.0..3.0f64, z in -3.0..3.0f64,
        ) {
            let v = DVec3::new(x, y, z);
            // Canonical vectors (angle at most π) come back unchanged.
            let v = if v.length() > PI { v * (PI - 1e-6) / v.length() } else { v };
            let back = quat_to_rotvec(rotvec_to_quat(v));
            prop_assert!((back - v).length() < 1e-9, "{v} -> {back}");
        }

        #[test]
        fn continuous_rotvec_is_the_same_rotation(
            x in -3.0..3.0f64, y in -3.0..3.0f64, z in -3.0..3.0f64,
            px in -9.0..9.0f64, py in -9.0..9.0f64, pz in -9.0..9.0f64,
        ) {
            let v = DVec3::new(x, y, z);
            let kept = continuous_rotvec(v, DVec3::new(px, py, pz));
            prop_assert!(max_abs_diff(&rotvec_to_matrix(v), &rotvec_to_matrix(kept)) < 1e-9);
        }
    }
}
