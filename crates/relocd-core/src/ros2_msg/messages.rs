//! The ROS 2 messages the bridge reads, decoded from CDR and checked before use.
//!
//! `nav_msgs/msg/Odometry` gives the VIO pose (REP-105: `header.frame_id` is the world,
//! `child_frame_id` the moving frame, the twist is expressed in the child frame), and
//! `sensor_msgs/msg/Image` the stereo images. On DDS their type names are
//! `nav_msgs::msg::dds_::Odometry_` and `sensor_msgs::msg::dds_::Image_`, and a ROS topic `/x`
//! is the DDS topic `rt/x` (the ROS 2 RMW naming rule).

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use super::cdr::{CdrError, CdrReader, CdrWriter, Encoding};

pub const ODOMETRY_TYPE: &str = "nav_msgs::msg::dds_::Odometry_";
pub const IMAGE_TYPE: &str = "sensor_msgs::msg::dds_::Image_";
/// The schema names rosbag2 writes in MCAP files.
pub const ODOMETRY_SCHEMA: &str = "nav_msgs/msg/Odometry";
pub const IMAGE_SCHEMA: &str = "sensor_msgs/msg/Image";

/// The DDS topic of a ROS 2 topic name (`/vio/odom` → `rt/vio/odom`).
pub fn dds_topic(ros_topic: &str) -> String {
    format!("rt/{}", ros_topic.trim_start_matches('/'))
}

/// A ROS time stamp in nanoseconds; `None` before the epoch or with nanoseconds ≥ 1 s.
fn stamp_ns(sec: i32, nanosec: u32) -> Option<u64> {
    if sec < 0 || nanosec >= 1_000_000_000 {
        return None;
    }
    Some(sec as u64 * 1_000_000_000 + u64::from(nanosec))
}

fn header<'a>(r: &mut CdrReader<'a>) -> Result<(u64, &'a str), CdrError> {
    let sec = r.i32("header.stamp.sec")?;
    let nanosec = r.u32("header.stamp.nanosec")?;
    let frame = r.string("header.frame_id")?;
    let t = stamp_ns(sec, nanosec).ok_or_else(|| CdrError::Invalid {
        field: "header.stamp",
        message: format!("{sec} s {nanosec} ns is not a time after the epoch"),
    })?;
    Ok((t, frame))
}

/// One odometry message: the child frame's pose in the VIO world, and its velocity.
#[derive(Debug, Clone, PartialEq)]
pub struct Odometry {
    pub stamp_ns: u64,
    /// Child frame in the world frame (`header.frame_id`, ENU by REP-103).
    pub world_from_child: Isometry3<f64>,
    /// Diagonal of the 6×6 pose covariance: x, y, z (m²), roll, pitch, yaw (rad²).
    pub pose_variance: [f64; 6],
    /// Linear and angular velocity of the child frame, in the child frame (m/s, rad/s).
    pub linear_child_mps: Vector3<f64>,
    pub angular_child_radps: Vector3<f64>,
}

fn vec3(r: &mut CdrReader<'_>, field: &'static str) -> Result<Vector3<f64>, CdrError> {
    Ok(Vector3::from(r.f64_array::<3>(field)?))
}

fn finite(field: &'static str, xs: &[f64]) -> Result<(), CdrError> {
    if xs.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(CdrError::Invalid {
            field,
            message: "holds NaN or infinity".to_string(),
        })
    }
}

/// Decodes `nav_msgs/msg/Odometry`; the orientation must be a quaternion of norm 1 ± 1 %.
pub fn decode_odometry(body: &[u8], enc: Encoding) -> Result<Odometry, CdrError> {
    let mut r = CdrReader::new(body, enc);
    let (stamp_ns, _world) = header(&mut r)?;
    let _child = r.string("child_frame_id")?;
    let p = vec3(&mut r, "pose.pose.position")?;
    let q = r.f64_array::<4>("pose.pose.orientation")?;
    let cov = r.f64_array::<36>("pose.covariance")?;
    let lin = vec3(&mut r, "twist.twist.linear")?;
    let ang = vec3(&mut r, "twist.twist.angular")?;
    // Read, though unused, so that a message cut short anywhere is refused.
    let _twist_covariance = r.f64_array::<36>("twist.covariance")?;
    finite("pose.pose.position", p.as_slice())?;
    finite("pose.pose.orientation", &q)?;
    finite("twist.twist", &[lin.x, lin.y, lin.z, ang.x, ang.y, ang.z])?;
    let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
    if (quat.norm() - 1.0).abs() > 0.01 {
        return Err(CdrError::Invalid {
            field: "pose.pose.orientation",
            message: format!("norm {:.4}, expected a unit quaternion", quat.norm()),
        });
    }
    let pose_variance = [cov[0], cov[7], cov[14], cov[21], cov[28], cov[35]];
    Ok(Odometry {
        stamp_ns,
        world_from_child: Isometry3::from_parts(
            Translation3::from(p),
            UnitQuaternion::from_quaternion(quat),
        ),
        pose_variance,
        linear_child_mps: lin,
        angular_child_radps: ang,
    })
}

/// Pixel layouts the bridge turns into relocd's mono8.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelEncoding {
    Mono8,
    Bgr8,
    Rgb8,
}

impl PixelEncoding {
    fn parse(s: &str) -> Option<PixelEncoding> {
        match s {
            "mono8" | "8UC1" => Some(PixelEncoding::Mono8),
            "bgr8" => Some(PixelEncoding::Bgr8),
            "rgb8" => Some(PixelEncoding::Rgb8),
            _ => None,
        }
    }

    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelEncoding::Mono8 => 1,
            PixelEncoding::Bgr8 | PixelEncoding::Rgb8 => 3,
        }
    }
}

/// One `sensor_msgs/msg/Image`, its pixels borrowed from the message buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct Image<'a> {
    pub stamp_ns: u64,
    pub width: u32,
    pub height: u32,
    pub encoding: PixelEncoding,
    /// Bytes per row in `data`.
    pub step: u32,
    pub data: &'a [u8],
}

/// Decodes `sensor_msgs/msg/Image`. Sizes are checked against `max_pixels` and against the
/// bytes actually present before anything is done with them.
pub fn decode_image(body: &[u8], enc: Encoding, max_pixels: u64) -> Result<Image<'_>, CdrError> {
    let mut r = CdrReader::new(body, enc);
    let (stamp_ns, _frame) = header(&mut r)?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let enc_name = r.string("encoding")?;
    let _big_endian = r.u8("is_bigendian")?;
    let step = r.u32("step")?;
    let data = r.bytes("data")?;
    let encoding = PixelEncoding::parse(enc_name).ok_or_else(|| CdrError::Invalid {
        field: "encoding",
        message: format!("{enc_name:?} is not one of mono8, bgr8, rgb8"),
    })?;
    let pixels = u64::from(width) * u64::from(height);
    if width == 0 || height == 0 || pixels > max_pixels {
        return Err(CdrError::Invalid {
            field: "width/height",
            message: format!("{width}x{height} is outside 1..={max_pixels} pixels"),
        });
    }
    let row = u64::from(width) * encoding.bytes_per_pixel() as u64;
    if u64::from(step) < row {
        return Err(CdrError::Invalid {
            field: "step",
            message: format!("{step} bytes per row, fewer than {width} px × {enc_name} ({row})"),
        });
    }
    if (data.len() as u64) < u64::from(step) * u64::from(height - 1) + row {
        return Err(CdrError::Invalid {
            field: "data",
            message: format!(
                "{} bytes, fewer than {height} rows of {step} bytes",
                data.len()
            ),
        });
    }
    Ok(Image {
        stamp_ns,
        width,
        height,
        encoding,
        step,
        data,
    })
}

impl Image<'_> {
    /// Writes the image as mono8 rows of `width` bytes into `out` (ITU-R BT.601 luma for
    /// colour, integer weights 77/150/29 out of 256). `out` must hold `width * height` bytes.
    pub fn write_mono8(&self, out: &mut [std::mem::MaybeUninit<u8>]) {
        let (w, step) = (self.width as usize, self.step as usize);
        for (y, dst) in out
            .chunks_exact_mut(w)
            .take(self.height as usize)
            .enumerate()
        {
            let src = &self.data[y * step..];
            match self.encoding {
                PixelEncoding::Mono8 => {
                    // SAFETY: `MaybeUninit<u8>` has the layout of `u8`; `dst` and `src` hold
                    // at least `w` bytes each (the row was checked against `data`) and do not
                    // overlap (one is the message buffer, the other the loan).
                    unsafe {
                        std::ptr::copy_nonoverlapping(
                            src.as_ptr(),
                            dst.as_mut_ptr().cast::<u8>(),
                            w,
                        );
                    }
                }
                PixelEncoding::Bgr8 | PixelEncoding::Rgb8 => {
                    let (ri, bi) = if self.encoding == PixelEncoding::Rgb8 {
                        (0, 2)
                    } else {
                        (2, 0)
                    };
                    for (d, px) in dst.iter_mut().zip(src[..3 * w].chunks_exact(3)) {
                        let v = 77 * u32::from(px[ri])
                            + 150 * u32::from(px[1])
                            + 29 * u32::from(px[bi]);
                        d.write((v >> 8) as u8);
                    }
                }
            }
        }
    }
}

fn encode_header(w: &mut CdrWriter, t_ns: u64, frame: &str) {
    w.i32((t_ns / 1_000_000_000) as i32);
    w.u32((t_ns % 1_000_000_000) as u32);
    w.string(frame);
}

/// `nav_msgs/msg/Odometry` as XCDR1 (the body, without the encapsulation header), with a
/// 1 cm / 0.5 deg pose covariance; for the bridge's benchmark and tests.
pub fn encode_odometry(
    t_ns: u64,
    world_from_child: &Isometry3<f64>,
    v_child: Vector3<f64>,
) -> Vec<u8> {
    let mut w = CdrWriter::default();
    encode_header(&mut w, t_ns, "odom");
    w.string("imu");
    let p = world_from_child.translation.vector;
    let q = world_from_child.rotation.coords;
    [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
        .iter()
        .for_each(|x| w.f64(*x));
    let var = [1e-4, 1e-4, 1e-4, 7.6e-5, 7.6e-5, 7.6e-5];
    (0..36).for_each(|i| w.f64(if i % 7 == 0 { var[i / 7] } else { 0.0 }));
    [v_child.x, v_child.y, v_child.z, 0.0, 0.0, 0.0]
        .iter()
        .for_each(|x| w.f64(*x));
    (0..36).for_each(|_| w.f64(0.0));
    w.finish()
}

/// `sensor_msgs/msg/Image` as XCDR1 (the body); for the bridge's benchmark and tests.
pub fn encode_image(
    t_ns: u64,
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    data: &[u8],
) -> Vec<u8> {
    let mut w = CdrWriter::default();
    encode_header(&mut w, t_ns, "camera");
    w.u32(height);
    w.u32(width);
    w.string(encoding);
    w.u8(0);
    w.u32(step);
    w.bytes(data);
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn odometry_bytes(t_ns: u64, p: [f64; 3], q_xyzw: [f64; 4], v_child: [f64; 3]) -> Vec<u8> {
        let q = Quaternion::new(q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]);
        encode_odometry(
            t_ns,
            &Isometry3::from_parts(
                Translation3::new(p[0], p[1], p[2]),
                UnitQuaternion::new_unchecked(q),
            ),
            Vector3::from(v_child),
        )
    }

    fn image_bytes(t_ns: u64, w_px: u32, h_px: u32, encoding: &str, data: &[u8]) -> Vec<u8> {
        let bpp = if encoding == "mono8" { 1 } else { 3 };
        encode_image(t_ns, w_px, h_px, encoding, w_px * bpp, data)
    }

    const LE1: Encoding = Encoding {
        little_endian: true,
        max_align: 8,
    };

    #[test]
    fn odometry_round_trip() {
        let b = odometry_bytes(
            1_500_000_000_250,
            [1.0, 2.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.5, 0.0, 0.0],
        );
        let o = decode_odometry(&b, LE1).unwrap();
        assert_eq!(o.stamp_ns, 1_500_000_000_250);
        assert_eq!(
            o.world_from_child.translation.vector,
            Vector3::new(1.0, 2.0, 3.0)
        );
        assert_eq!(o.pose_variance[0], 1e-4);
        assert_eq!(o.linear_child_mps.x, 0.5);
        let bad = odometry_bytes(1, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 2.0], [0.0; 3]);
        let e = decode_odometry(&bad, LE1).unwrap_err();
        assert!(e.to_string().contains("pose.pose.orientation"), "{e}");
        let nan = odometry_bytes(1, [f64::NAN, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0], [0.0; 3]);
        assert!(decode_odometry(&nan, LE1).is_err());
        assert!(decode_odometry(&b[..b.len() - 1], LE1).is_err());
    }

    #[test]
    fn images_are_checked_and_colour_becomes_luma() {
        let b = image_bytes(5, 2, 1, "rgb8", &[255, 0, 0, 0, 0, 255]);
        let im = decode_image(&b, LE1, 100).unwrap();
        let mut out = [std::mem::MaybeUninit::new(0u8); 2];
        im.write_mono8(&mut out);
        // SAFETY: write_mono8 wrote every byte of `out`.
        let out: [u8; 2] = unsafe { std::mem::transmute(out) };
        assert_eq!(out, [76, 28]);
        let e = decode_image(&image_bytes(5, 2, 1, "mono16", &[0; 4]), LE1, 100).unwrap_err();
        assert!(e.to_string().contains("encoding"), "{e}");
        let e = decode_image(&image_bytes(5, 4, 4, "mono8", &[0; 15]), LE1, 100).unwrap_err();
        assert!(e.to_string().contains("data"), "{e}");
        let e = decode_image(&image_bytes(5, 20, 20, "mono8", &[0; 400]), LE1, 100).unwrap_err();
        assert!(e.to_string().contains("width/height"), "{e}");
    }
}
