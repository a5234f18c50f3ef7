//! The autopilot's IMU, synthesised from the mission's truth: delta angles and delta
//! velocities in the FRD body at PX4's sensor rate, with a MEMS IMU's white noise and bias
//! random walk.
//!
//! The truth is known at the camera frames only (20 Hz), so it is first made smooth: positions
//! by a natural cubic spline per axis (continuous acceleration), attitudes by a cubic in the
//! tangent space of each frame's rotation (continuous rate). The EKF's estimate is then judged
//! against the same smooth path ([`SmoothTruth::pose`]), so the IMU and the truth agree.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use relocd_core::util::rng::SimRng;

/// Standard gravity (m/s²), ENU: the truth frame's z is up.
const GRAVITY_ENU: Vector3<f64> = Vector3::new(0.0, 0.0, -9.80665);

/// IMU sample period: PX4 integrates its IMU to 200 Hz (`IMU_INTEG_RATE` default) before EKF2.
pub const IMU_PERIOD_US: u64 = 5_000;

/// Noise of the simulated IMU. The defaults are the ADIS16448 of the EuRoC MAV (EuRoC's
/// `imu0/sensor.yaml`, measured on the flying vehicle), a real drone's IMU, plus a constant
/// turn-on bias.
#[derive(Clone, Copy, Debug)]
pub struct ImuNoise {
    /// Gyroscope white noise density (rad/s/√Hz).
    pub gyro_noise_density: f64,
    /// Gyroscope bias random walk (rad/s²/√Hz).
    pub gyro_random_walk: f64,
    /// Accelerometer white noise density (m/s²/√Hz).
    pub accel_noise_density: f64,
    /// Accelerometer bias random walk (m/s³/√Hz).
    pub accel_random_walk: f64,
    /// Turn-on biases, FRD (rad/s, m/s²).
    pub gyro_bias: [f64; 3],
    pub accel_bias: [f64; 3],
}

impl Default for ImuNoise {
    fn default() -> Self {
        ImuNoise {
            gyro_noise_density: 1.6968e-4,
            gyro_random_walk: 1.9393e-5,
            accel_noise_density: 2.0e-3,
            accel_random_walk: 3.0e-3,
            gyro_bias: [0.003, -0.002, 0.004],
            accel_bias: [0.05, -0.04, 0.03],
        }
    }
}

/// One IMU sample as EKF2 takes it: the integrals over the `dt_s` before `time_us`.
#[derive(Clone, Copy, Debug)]
pub struct ImuDelta {
    pub time_us: u64,
    pub delta_angle_frd_rad: [f32; 3],
    pub delta_velocity_frd_mps: [f32; 3],
    pub dt_s: f32,
}

/// The truth as a smooth function of time: FLU body in the truth's ENU frame.
pub struct SmoothTruth {
    t_s: Vec<f64>,
    rotations: Vec<UnitQuaternion<f64>>,
    /// Body rate at each knot (FLU, rad/s), for the attitude cubic's tangents.
    rates: Vec<Vector3<f64>>,
    /// Per axis: second derivatives of the natural cubic spline at the knots.
    position: [Vec<f64>; 3],
    position_m2: [Vec<f64>; 3],
}

/// Second derivatives of the natural cubic spline through (t, y) (tridiagonal solve).
fn natural_spline(t: &[f64], y: &[f64]) -> Vec<f64> {
    let n = t.len();
    let mut m = vec![0.0; n];
    if n < 3 {
        return m;
    }
    let (mut c, mut d) = (vec![0.0; n], vec![0.0; n]);
    for i in 1..n - 1 {
        let (h0, h1) = (t[i] - t[i - 1], t[i + 1] - t[i]);
        let a = h0 / 6.0;
        let b = (h0 + h1) / 3.0;
        let cc = h1 / 6.0;
        let r = (y[i + 1] - y[i]) / h1 - (y[i] - y[i - 1]) / h0;
        let denom = b - a * c[i - 1];
        c[i] = cc / denom;
        d[i] = (r - a * d[i - 1]) / denom;
    }
    for i in (1..n - 1).rev() {
        m[i] = d[i] - c[i] * m[i + 1];
    }
    m
}

impl SmoothTruth {
    /// The path through `knots` (time in s, strictly increasing; FLU body in ENU).
    pub fn new(knots: &[(f64, Isometry3<f64>)]) -> SmoothTruth {
        let t_s: Vec<f64> = knots.iter().map(|k| k.0).collect();
        let rotations: Vec<UnitQuaternion<f64>> = knots.iter().map(|k| k.1.rotation).collect();
        let n = knots.len();
        let rates = (0..n)
            .map(|i| {
                if i == 0 || i + 1 == n {
                    Vector3::zeros()
                } else {
                    (rotations[i - 1].inverse() * rotations[i + 1]).scaled_axis()
                        / (t_s[i + 1] - t_s[i - 1])
                }
            })
            .collect();
        let position: [Vec<f64>; 3] =
            std::array::from_fn(|a| knots.iter().map(|k| k.1.translation.vector[a]).collect());
        let position_m2 = std::array::from_fn(|a| natural_spline(&t_s, &position[a]));
        SmoothTruth {
            t_s,
            rotations,
            rates,
            position,
            position_m2,
        }
    }

    pub fn start_s(&self) -> f64 {
        self.t_s.first().copied().unwrap_or(0.0)
    }

    pub fn end_s(&self) -> f64 {
        self.t_s.last().copied().unwrap_or(0.0)
    }

    /// The segment holding `t` (clamped to the path) and the fraction into it.
    fn segment(&self, t: f64) -> (usize, f64, f64) {
        let n = self.t_s.len();
        if n < 2 {
            return (0, 0.0, 1.0);
        }
        let t = t.clamp(self.t_s[0], self.t_s[n - 1]);
        let k = self.t_s.partition_point(|&x| x <= t).clamp(1, n - 1) - 1;
        let h = self.t_s[k + 1] - self.t_s[k];
        (k, (t - self.t_s[k]) / h, h)
    }

    /// Position (m) and acceleration (m/s²), ENU.
    fn position_and_acceleration(&self, t: f64) -> (Vector3<f64>, Vector3<f64>) {
        if self.t_s.len() < 2 {
            let p = Vector3::from_fn(|a, _| self.position[a].first().copied().unwrap_or(0.0));
            return (p, Vector3::zeros());
        }
        let (k, s, h) = self.segment(t);
        let (mut p, mut acc) = (Vector3::zeros(), Vector3::zeros());
        for a in 0..3 {
            let (y0, y1) = (self.position[a][k], self.position[a][k + 1]);
            let (m0, m1) = (self.position_m2[a][k], self.position_m2[a][k + 1]);
            let (u, v) = (1.0 - s, s);
            p[a] = u * y0 + v * y1 + h * h / 6.0 * ((u * u * u - u) * m0 + (v * v * v - v) * m1);
            acc[a] = u * m0 + v * m1;
        }
        (p, acc)
    }

    fn rotation(&self, t: f64) -> UnitQuaternion<f64> {
        if self.t_s.len() < 2 {
            return self.rotations.first().copied().unwrap_or_default();
        }
        let (k, s, h) = self.segment(t);
        let d = (self.rotations[k].inverse() * self.rotations[k + 1]).scaled_axis();
        let (s2, s3) = (s * s, s * s * s);
        let tangent = (s3 - 2.0 * s2 + s) * h * self.rates[k] + (s3 - s2) * h * self.rates[k + 1];
        let offset = (-2.0 * s3 + 3.0 * s2) * d + tangent;
        self.rotations[k] * UnitQuaternion::from_scaled_axis(offset)
    }

    /// The truth pose at `t` (s): FLU body in ENU.
    pub fn pose(&self, t: f64) -> Isometry3<f64> {
        let (p, _) = self.position_and_acceleration(t);
        Isometry3::from_parts(Translation3::from(p), self.rotation(t))
    }

    /// Specific force (m/s²) in the FLU body at `t`.
    fn specific_force_flu(&self, t: f64) -> Vector3<f64> {
        let (_, a) = self.position_and_acceleration(t);
        self.rotation(t)
            .inverse_transform_vector(&(a - GRAVITY_ENU))
    }
}

fn frd(v: Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, -v.y, -v.z)
}

/// The IMU along `truth` from `start_us` to `end_us` (autopilot clock, µs), the truth's time
/// being `truth_s = (t_us - truth_origin_us) * 1e-6`. Before the path starts and after it
/// ends the vehicle rests at its ends (the autopilot is up before the flight).
pub fn synthesise(
    truth: &SmoothTruth,
    truth_origin_us: i64,
    start_us: u64,
    end_us: u64,
    noise: &ImuNoise,
    seed: u64,
) -> Vec<ImuDelta> {
    let mut rng = SimRng::new(seed);
    let dt = IMU_PERIOD_US as f64 * 1e-6;
    let truth_s = |t_us: u64| (t_us as i64 - truth_origin_us) as f64 * 1e-6;
    let mut gyro_bias = Vector3::from(noise.gyro_bias);
    let mut accel_bias = Vector3::from(noise.accel_bias);
    let mut out = Vec::new();
    let mut t = start_us;
    while t + IMU_PERIOD_US <= end_us {
        let (a, b) = (truth_s(t), truth_s(t + IMU_PERIOD_US));
        let angle = (truth.rotation(a).inverse() * truth.rotation(b)).scaled_axis();
        // Simpson's rule over the interval in the turning body (within 5 ms it turns by less
        // than 0.5° at the missions' rates, so the frame change inside is left out).
        let f = (truth.specific_force_flu(a)
            + 4.0 * truth.specific_force_flu(0.5 * (a + b))
            + truth.specific_force_flu(b))
            / 6.0;
        let dv = f * dt;
        let mut gauss = || Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let angle_frd =
            frd(angle) + gyro_bias * dt + gauss() * noise.gyro_noise_density * dt.sqrt();
        let dv_frd = frd(dv) + accel_bias * dt + gauss() * noise.accel_noise_density * dt.sqrt();
        gyro_bias += gauss() * noise.gyro_random_walk * dt.sqrt();
        accel_bias += gauss() * noise.accel_random_walk * dt.sqrt();
        t += IMU_PERIOD_US;
        out.push(ImuDelta {
            time_us: t,
            delta_angle_frd_rad: angle_frd.map(|x| x as f32).into(),
            delta_velocity_frd_mps: dv_frd.map(|x| x as f32).into(),
            dt_s: dt as f32,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A level circle at 1 m/s, radius 2 m, the nose along the path.
    fn circle(t: f64) -> Isometry3<f64> {
        let w = 0.5;
        let p = Vector3::new(2.0 * (w * t).cos(), 2.0 * (w * t).sin(), 1.0);
        Isometry3::from_parts(
            Translation3::from(p),
            UnitQuaternion::from_euler_angles(0.0, 0.0, w * t + std::f64::consts::FRAC_PI_2),
        )
    }

    #[test]
    fn a_noiseless_imu_integrates_back_to_the_truth() {
        let knots: Vec<(f64, Isometry3<f64>)> = (0..=200)
            .map(|i| (i as f64 * 0.05, circle(i as f64 * 0.05)))
            .collect();
        let truth = SmoothTruth::new(&knots);
        // The spline meets the knots, and between them stays within 1 mm of the circle.
        assert!(
            (truth.pose(3.0).translation.vector - circle(3.0).translation.vector).norm() < 1e-9
        );
        assert!(
            (truth.pose(3.025).translation.vector - circle(3.025).translation.vector).norm() < 1e-3
        );
        let quiet = ImuNoise {
            gyro_noise_density: 0.0,
            gyro_random_walk: 0.0,
            accel_noise_density: 0.0,
            accel_random_walk: 0.0,
            gyro_bias: [0.0; 3],
            accel_bias: [0.0; 3],
        };
        let imu = synthesise(&truth, 0, 1_000_000, 9_000_000, &quiet, 1);
        assert_eq!(imu.len(), 1600);
        // Centripetal 0.5 m/s², pointing left (FRD −y), plus gravity's reaction (FRD −z).
        let dv = imu[800]
            .delta_velocity_frd_mps
            .map(|x| f64::from(x) / 0.005);
        assert!(
            (dv[1] + 0.5).abs() < 0.01 && (dv[2] + 9.80665).abs() < 0.01,
            "{dv:?}"
        );
        // Strap-down integration from the truth at 1 s ends at the truth at 9 s.
        let start = truth.pose(1.0);
        let mut q = start.rotation;
        let mut v = Vector3::new(-(0.5f64).sin() * 1.0, (0.5f64).cos() * 1.0, 0.0);
        let mut p = start.translation.vector;
        for s in &imu {
            let da = frd(Vector3::from(s.delta_angle_frd_rad.map(f64::from)));
            let dvb = frd(Vector3::from(s.delta_velocity_frd_mps.map(f64::from)));
            let q_mid = q * UnitQuaternion::from_scaled_axis(da * 0.5);
            let dv_world = q_mid * dvb + GRAVITY_ENU * 0.005;
            p += (v + 0.5 * dv_world) * 0.005;
            v += dv_world;
            q *= UnitQuaternion::from_scaled_axis(da);
        }
        let end = truth.pose(9.0);
        assert!(
            (p - end.translation.vector).norm() < 0.05,
            "{p} vs {}",
            end.translation.vector
        );
        assert!(q.angle_to(&end.rotation) < 1e-3);
    }
}
