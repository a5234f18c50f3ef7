//! The residuals of the pose graph. Odometry and loops are SE(3) relative poses (6-DoF) or
//! a translation and a yaw difference (4-DoF); loops carry a switch variable.

use factrs::{
    assign_symbols,
    containers::{Key, Values},
    linalg::{DiffResult, ForwardProp, MatrixX, Numeric, VectorX},
    residuals::{Residual2, Residual3},
    variables::{MatrixLieGroup, SE3, SO3, Variable, VectorVar1, VectorVar4},
};
use nalgebra::{
    Const, Isometry3, Matrix3, Matrix6, Quaternion, Translation3, UnitQuaternion, Vector3,
};

assign_symbols!(X: SE3; P: VectorVar4; S: VectorVar1);

pub(super) fn to_se3(p: &Isometry3<f64>) -> SE3 {
    let q = p.rotation;
    SE3::from_rot_trans(SO3::from_xyzw(q.i, q.j, q.k, q.w), p.translation.vector)
}

pub(super) fn from_se3(x: &SE3) -> Isometry3<f64> {
    let v = x.rot().xyzw;
    Isometry3::from_parts(
        Translation3::from(x.xyz().into_owned()),
        UnitQuaternion::new_normalize(Quaternion::new(v[3], v[0], v[1], v[2])),
    )
}

/// Yaw of a rotation that is (close to) a rotation about z.
pub(super) fn yaw_of(r: &Matrix3<f64>) -> f64 {
    r[(1, 0)].atan2(r[(0, 0)])
}

/// `r = (T_i · Z) ⊖ T_j = log(T_j⁻¹ · T_i · Z)` (factrs' right convention, rotation first) with
/// its Jacobians for right perturbations `T ← T · exp(δ)`:
/// `∂r/∂δ_i = J_r⁻¹(r) · Ad(Z⁻¹)` and `∂r/∂δ_j = −J_r⁻¹(r) · Ad(E⁻¹)`, `E = T_j⁻¹ T_i Z`, with
/// `J_r⁻¹(r) ≈ I + ½ ad(r)` (Solà et al., *A micro Lie theory*, 2018). Written out because
/// forward-mode dual numbers over SE(3) made each update several times slower.
fn between6(ti: &SE3, tj: &SE3, z: &SE3) -> (VectorX, Matrix6<f64>, Matrix6<f64>) {
    let e = tj.inverse().compose(ti).compose(z);
    let r = e.log();
    let mut ad = Matrix6::zeros();
    let w = Vector3::new(r[0], r[1], r[2]);
    let v = Vector3::new(r[3], r[4], r[5]);
    let (wx, vx) = (w.cross_matrix(), v.cross_matrix());
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&wx);
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&wx);
    ad.fixed_view_mut::<3, 3>(3, 0).copy_from(&vx);
    let jr_inv = Matrix6::identity() + ad * 0.5;
    let ji = jr_inv * z.inverse().adjoint();
    let jj = -(jr_inv * e.inverse().adjoint());
    (r, ji, jj)
}

/// SE(3) odometry between two nodes: `(T_i · Z) ⊖ T_j`.
#[derive(Clone, Debug)]
pub(super) struct Between6 {
    pub(super) i_from_j: SE3,
}

#[factrs::mark]
impl Residual2 for Between6 {
    type Differ = ForwardProp<Const<12>>;
    type V1 = SE3;
    type V2 = SE3;
    type DimIn = Const<12>;
    type DimOut = Const<6>;

    fn residual2<T: Numeric>(&self, i: SE3<T>, j: SE3<T>) -> VectorX<T> {
        i.compose(&self.i_from_j.cast::<T>()).ominus(&j)
    }

    fn residual2_jacobian(&self, values: &Values, keys: &[Key]) -> DiffResult<VectorX, MatrixX> {
        let (Some(i), Some(j)) = (
            values.get_unchecked::<_, SE3>(keys[0]),
            values.get_unchecked::<_, SE3>(keys[1]),
        ) else {
            // The graph is built with every key present; nothing to linearise otherwise.
            return DiffResult {
                value: VectorX::zeros(6),
                diff: MatrixX::zeros(6, 12),
            };
        };
        let (r, ji, jj) = between6(i, j, &self.i_from_j);
        let mut diff = MatrixX::zeros(6, 12);
        diff.view_mut((0, 0), (6, 6)).copy_from(&ji);
        diff.view_mut((0, 6), (6, 6)).copy_from(&jj);
        DiffResult { value: r, diff }
    }
}

/// Appends the switch prior's residual `1 − s` (whitened by Ξ through the factor's noise) to a
/// loop residual scaled by `s`: Sünderhauf & Protzel's switched loop and switch prior in one
/// factor, which halves the factors the solver handles per loop.
fn switched<T: Numeric>(r: VectorX<T>, s: T) -> VectorX<T> {
    let n = r.len();
    VectorX::from_iterator(
        n + 1,
        r.iter()
            .map(|x| *x * s)
            .chain(std::iter::once(T::from(1.0) - s)),
    )
}

/// Switched SE(3) loop with its switch prior: `[s · ((T_q · Z) ⊖ T_m); 1 − s]`.
#[derive(Clone, Debug)]
pub(super) struct SwitchedBetween6 {
    pub(super) query_from_matched: SE3,
}

#[factrs::mark]
impl Residual3 for SwitchedBetween6 {
    type Differ = ForwardProp<Const<13>>;
    type V1 = SE3;
    type V2 = SE3;
    type V3 = VectorVar1;
    type DimIn = Const<13>;
    type DimOut = Const<7>;

    fn residual3<T: Numeric>(&self, q: SE3<T>, m: SE3<T>, s: VectorVar1<T>) -> VectorX<T> {
        switched(
            q.compose(&self.query_from_matched.cast::<T>()).ominus(&m),
            s.0[0],
        )
    }

    fn residual3_jacobian(&self, values: &Values, keys: &[Key]) -> DiffResult<VectorX, MatrixX> {
        let (Some(q), Some(m), Some(s)) = (
            values.get_unchecked::<_, SE3>(keys[0]),
            values.get_unchecked::<_, SE3>(keys[1]),
            values.get_unchecked::<_, VectorVar1>(keys[2]),
        ) else {
            return DiffResult {
                value: VectorX::zeros(7),
                diff: MatrixX::zeros(7, 13),
            };
        };
        let s = s.0[0];
        let (r, jq, jm) = between6(q, m, &self.query_from_matched);
        let mut diff = MatrixX::zeros(7, 13);
        diff.view_mut((0, 0), (6, 6)).copy_from(&(jq * s));
        diff.view_mut((0, 6), (6, 6)).copy_from(&(jm * s));
        diff.view_mut((0, 12), (6, 1)).copy_from(&r);
        diff[(6, 12)] = -1.0;
        DiffResult {
            value: switched(r, s),
            diff,
        }
    }
}

/// Relative 4-DoF constraint between nodes `i` and `j` whose attitude is `Rz(a) · R_vio`
/// (roll and pitch stay the VIO's, observable from gravity): the translation of `j` in `i`'s
/// body frame and the difference of the yaw corrections (after Qin et al., VINS-Mono, 4-DoF
/// pose graph).
#[derive(Clone, Debug)]
pub(super) struct Relative4 {
    r_vio_i: Matrix3<f64>,
    j_in_i_m: Vector3<f64>,
    yaw_ij: f64,
}

impl Relative4 {
    pub(super) fn new(
        vio_i: &Isometry3<f64>,
        vio_j: &Isometry3<f64>,
        i_from_j: &Isometry3<f64>,
    ) -> Self {
        let r_i = vio_i.rotation.to_rotation_matrix().into_inner();
        let r_j = vio_j.rotation.to_rotation_matrix().into_inner();
        let r_ij = i_from_j.rotation.to_rotation_matrix().into_inner();
        Self {
            r_vio_i: r_i,
            j_in_i_m: i_from_j.translation.vector,
            yaw_ij: yaw_of(&(r_i * r_ij * r_j.transpose())),
        }
    }

    fn error<T: Numeric>(&self, i: &VectorVar4<T>, j: &VectorVar4<T>) -> VectorX<T> {
        let (c, s) = (i.0[3].cos(), i.0[3].sin());
        let d = Vector3::new(j.0[0] - i.0[0], j.0[1] - i.0[1], j.0[2] - i.0[2]);
        let rzt_d = Vector3::new(c * d.x + s * d.y, c * d.y - s * d.x, d.z);
        let t = self.r_vio_i.cast::<T>().transpose() * rzt_d - self.j_in_i_m.cast::<T>();
        let dyaw = j.0[3] - i.0[3] - T::from(self.yaw_ij);
        let dyaw = dyaw.sin().atan2(dyaw.cos());
        VectorX::from_vec(vec![t.x, t.y, t.z, dyaw])
    }
}

#[factrs::mark]
impl Residual2 for Relative4 {
    type Differ = ForwardProp<Const<8>>;
    type V1 = VectorVar4;
    type V2 = VectorVar4;
    type DimIn = Const<8>;
    type DimOut = Const<4>;

    fn residual2<T: Numeric>(&self, i: VectorVar4<T>, j: VectorVar4<T>) -> VectorX<T> {
        self.error(&i, &j)
    }
}

/// Switched 4-DoF loop with its switch prior: `[s · Relative4; 1 − s]`.
#[derive(Clone, Debug)]
pub(super) struct SwitchedRelative4(pub(super) Relative4);

#[factrs::mark]
impl Residual3 for SwitchedRelative4 {
    type Differ = ForwardProp<Const<9>>;
    type V1 = VectorVar4;
    type V2 = VectorVar4;
    type V3 = VectorVar1;
    type DimIn = Const<9>;
    type DimOut = Const<5>;

    fn residual3<T: Numeric>(
        &self,
        i: VectorVar4<T>,
        j: VectorVar4<T>,
        s: VectorVar1<T>,
    ) -> VectorX<T> {
        switched(self.0.error(&i, &j), s.0[0])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use factrs::residuals::BetweenResidual;

    #[test]
    fn analytic_between_jacobian_matches_autodiff() {
        let ti = Isometry3::new(Vector3::new(1.0, 2.0, 0.5), Vector3::new(0.2, -0.1, 0.7));
        let z = Isometry3::new(Vector3::new(0.3, -0.4, 0.1), Vector3::new(0.05, 0.1, -0.2));
        // T_j close to T_i · Z: a small residual, where J_r⁻¹ ≈ I + ½ ad(r) is accurate.
        let tj =
            ti * z * Isometry3::new(Vector3::new(0.01, 0.0, -0.02), Vector3::new(0.0, 0.01, 0.0));
        let mut values = Values::new();
        values.insert(X(0), to_se3(&ti));
        values.insert(X(1), to_se3(&tj));
        let keys = [Key::from(X(0)), Key::from(X(1))];
        let ours = Between6 {
            i_from_j: to_se3(&z),
        }
        .residual2_jacobian(&values, &keys);
        let auto = BetweenResidual::new(to_se3(&z)).residual2_jacobian(&values, &keys);
        assert!((ours.value - auto.value).norm() < 1e-12);
        let err = (ours.diff - auto.diff).abs().max();
        assert!(err < 1e-3, "Jacobians differ by {err}");

        values.insert(S(0), VectorVar1::new(0.7));
        let keys = [Key::from(X(0)), Key::from(X(1)), Key::from(S(0))];
        let res = SwitchedBetween6 {
            query_from_matched: to_se3(&z),
        };
        let ours = res.residual3_jacobian(&values, &keys);
        let (Some(q), Some(m), Some(sw)) = (values.get(X(0)), values.get(X(1)), values.get(S(0)))
        else {
            panic!("values missing");
        };
        let auto = <ForwardProp<Const<13>> as factrs::linalg::Diff>::jacobian_3(
            |a, b, c| res.residual3(a, b, c),
            q,
            m,
            sw,
        );
        assert!((ours.value - auto.value).norm() < 1e-12);
        let err = (ours.diff - auto.diff).abs().max();
        assert!(err < 1e-3, "switched Jacobians differ by {err}");
    }
}
