//! The MAVLink parameter protocol for relocd's tunables: `PARAM_REQUEST_LIST`,
//! `PARAM_REQUEST_READ` and `PARAM_SET`, each answered with `PARAM_VALUE`.
//!
//! Values travel as `f32`. Integers and words are sent as C-casts of their value (the
//! ArduPilot convention, which MAVProxy and QGroundControl decode for non-PX4 components), not
//! PX4's byte-wise encoding; every relocd integer is exact in an `f32`.

use mavlink::dialects::ardupilotmega::{MavParamType, PARAM_VALUE_DATA};

use crate::params::{Kind, ParamInfo, Params, SetError, Value};

/// The MAVLink type a parameter is announced with.
pub fn mav_type(kind: &Kind) -> MavParamType {
    match kind {
        Kind::Real { .. } => MavParamType::MAV_PARAM_TYPE_REAL32,
        Kind::Int { .. } | Kind::Choice(_) => MavParamType::MAV_PARAM_TYPE_INT32,
        Kind::Bool => MavParamType::MAV_PARAM_TYPE_UINT8,
        // Text parameters carry no MAVLink id (checked by a params test); never announced.
        Kind::Text { .. } | Kind::SystemIds | Kind::IpAddress | Kind::FilePath => {
            MavParamType::MAV_PARAM_TYPE_REAL32
        }
    }
}

fn to_f32(info: &ParamInfo, v: &Value) -> f32 {
    match (&info.kind, v) {
        (Kind::Choice(words), Value::Text(w)) => {
            words.iter().position(|x| x == w).unwrap_or(0) as f32
        }
        (_, Value::Real(x)) => *x as f32,
        (_, Value::Int(i)) => *i as f32,
        (_, Value::Bool(b)) => f32::from(u8::from(*b)),
        (_, Value::Text(_)) => f32::NAN,
    }
}

/// Decodes a received `f32` into the parameter's value; the error says what was expected.
fn from_f32(info: &ParamInfo, x: f32) -> Result<Value, String> {
    if !x.is_finite() {
        return Err(format!("{x} is not a finite number"));
    }
    let integral = || -> Result<i64, String> {
        if x.fract() != 0.0 {
            return Err(format!("{x} is not an integer"));
        }
        Ok(x as i64)
    };
    match &info.kind {
        // The shortest decimal that is this f32 (0.65, not 0.6499999761581421): what the
        // ground station's user typed.
        Kind::Real { .. } => Ok(Value::Real(
            x.to_string().parse::<f64>().unwrap_or(f64::from(x)),
        )),
        Kind::Int { .. } => integral().map(Value::Int),
        Kind::Bool => match integral()? {
            0 => Ok(Value::Bool(false)),
            1 => Ok(Value::Bool(true)),
            other => Err(format!("{other} is not 0 or 1")),
        },
        Kind::Choice(words) => {
            let i = integral()?;
            usize::try_from(i)
                .ok()
                .and_then(|i| words.get(i))
                .map(|w| Value::Text(w.to_string()))
                .ok_or_else(|| {
                    format!(
                        "{i} is not an index of {} (0..{})",
                        words.join(" | "),
                        words.len() - 1
                    )
                })
        }
        Kind::Text { .. } | Kind::SystemIds | Kind::IpAddress | Kind::FilePath => {
            Err("text parameters cannot be set over MAVLink".to_string())
        }
    }
}

/// The `PARAM_VALUE` for the parameter at `index` of the ground-station list.
pub fn param_value(params: &Params, index: usize) -> Option<PARAM_VALUE_DATA> {
    let all: Vec<&ParamInfo> = Params::mav_params().collect();
    let info = all.get(index)?;
    let value = params.get(info.path)?;
    Some(PARAM_VALUE_DATA {
        param_value: to_f32(info, &value),
        param_count: all.len() as u16,
        param_index: index as u16,
        param_id: info.mav_id.unwrap_or_default().into(),
        param_type: mav_type(&info.kind),
    })
}

/// Index of a parameter in the ground-station list, by `param_id`.
pub fn index_of(id: &str) -> Option<usize> {
    Params::mav_params().position(|p| p.mav_id == Some(id))
}

/// Applies a `PARAM_SET` of `x` announced as type `ty`. On success returns the changed
/// parameter; on rejection the parameters are unchanged and the reason names the
/// parameter and the expectation. A type other than the one the parameter is announced with
/// is refused: the sender has encoded the value for another parameter.
pub fn apply_set(
    params: &mut Params,
    id: &str,
    x: f32,
    ty: MavParamType,
) -> Result<&'static ParamInfo, String> {
    let info = crate::params::by_mav_id(id).ok_or_else(|| format!("{id}: no such parameter"))?;
    let want = mav_type(&info.kind);
    if ty != want {
        return Err(format!("{id}: param_type {ty:?}, expected {want:?}"));
    }
    let value = from_f32(info, x).map_err(|e| format!("{id}: {e}"))?;
    params.set(info.path, &value).map_err(|e| match e {
        SetError::Rejected { message, .. } => format!("{id}: {message}"),
        SetError::Unknown(p) => format!("{id}: no parameter {p}"),
    })?;
    Ok(info)
}

/// The `param_id` of a received message as text (NUL padding removed).
pub fn id_text(raw: &mavlink::types::CharArray<16>) -> String {
    raw.to_str()
        .unwrap_or("")
        .trim_end_matches('\0')
        .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    const REAL: MavParamType = MavParamType::MAV_PARAM_TYPE_REAL32;
    const INT: MavParamType = MavParamType::MAV_PARAM_TYPE_INT32;

    #[test]
    fn set_round_trips_each_kind_and_rejects_bad_values() {
        let mut p = Params::default();
        assert!(apply_set(&mut p, "PR_THRESHOLD", 0.65, REAL).is_ok());
        assert!((p.place_recognition.threshold - 0.65).abs() < 1e-6);
        assert!(apply_set(&mut p, "VIO_KID_FEAT", 25.0, INT).is_ok());
        assert_eq!(p.vio.kidnap_min_feat, 25);
        assert!(apply_set(&mut p, "FC_POSE_MSG", 1.0, INT).is_ok());
        assert_eq!(p.mavlink.pose_message, crate::params::PoseMessage::Odometry);

        let before = p.clone();
        let e = apply_set(&mut p, "PR_THRESHOLD", 1.5, REAL)
            .err()
            .unwrap_or_default();
        assert!(e.contains("outside the range [0, 1]"), "{e}");
        let e = apply_set(&mut p, "VIO_KID_FEAT", 2.5, INT)
            .err()
            .unwrap_or_default();
        assert!(e.contains("not an integer"), "{e}");
        let e = apply_set(&mut p, "FC_POSE_MSG", 7.0, INT)
            .err()
            .unwrap_or_default();
        assert!(e.contains("not an index"), "{e}");
        assert!(apply_set(&mut p, "NO_SUCH", 1.0, REAL).is_err());
        // 25 encoded as a float for an integer parameter: refused, not cast.
        let e = apply_set(&mut p, "VIO_KID_FEAT", 30.0, REAL)
            .err()
            .unwrap_or_default();
        assert!(e.contains("expected MAV_PARAM_TYPE_INT32"), "{e}");
        assert_eq!(p, before, "a rejected set changed the parameters");
    }

    #[test]
    fn values_carry_index_count_and_type() {
        let p = Params::default();
        let n = Params::mav_params().count();
        let i = index_of("VIO_KID_FEAT").unwrap_or(usize::MAX);
        let v = param_value(&p, i).expect("value");
        assert_eq!(v.param_count as usize, n);
        assert_eq!(v.param_index as usize, i);
        assert_eq!(v.param_value, 10.0);
        assert_eq!(v.param_type, MavParamType::MAV_PARAM_TYPE_INT32);
        assert_eq!(id_text(&v.param_id), "VIO_KID_FEAT");
        assert!(param_value(&p, n).is_none());
    }
}
