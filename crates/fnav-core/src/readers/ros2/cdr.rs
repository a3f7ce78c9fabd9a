//! CDR (OMG XCDR1, as ROS 2's middleware writes it) decoding for the few message types a
//! navigation recording needs: camera frames, poses and text markers.
//!
//! A CDR message starts with a 4-byte encapsulation header (`00 01` little endian, `00 00` big
//! endian); every primitive is aligned to its own size counted from the end of that header;
//! strings are a `u32` length that includes the terminating NUL; sequences are a `u32` count.

/// A cursor over one CDR message. Errors say which field could not be read.
pub struct Cdr<'a> {
    body: &'a [u8],
    at: usize,
    little_endian: bool,
}

pub type CdrResult<T> = std::result::Result<T, String>;

impl<'a> Cdr<'a> {
    pub fn new(message: &'a [u8]) -> CdrResult<Self> {
        let little_endian = match message {
            [0x00, 0x01, _, _, ..] => true,
            [0x00, 0x00, _, _, ..] => false,
            [a, b, _, _, ..] => return Err(format!("not plain CDR (encapsulation {a:02x} {b:02x})")),
            _ => return Err(format!("a {}-byte message is shorter than the CDR header", message.len())),
        };
        Ok(Cdr { body: &message[4..], at: 0, little_endian })
    }

    fn take(&mut self, len: usize, align: usize, field: &str) -> CdrResult<&'a [u8]> {
        let start = self.at.next_multiple_of(align);
        let end = start
            .checked_add(len)
            .filter(|&e| e <= self.body.len())
            .ok_or_else(|| format!("field `{field}` runs past the end of the {}-byte message", self.body.len() + 4))?;
        self.at = end;
        Ok(&self.body[start..end])
    }

    fn array<const N: usize>(&mut self, field: &str) -> CdrResult<[u8; N]> {
        #[allow(clippy::expect_used)] // take(N, ..) returns exactly N bytes or an error
        let mut bytes: [u8; N] = self.take(N, N, field)?.try_into().expect("took N bytes");
        if !self.little_endian {
            bytes.reverse();
        }
        Ok(bytes)
    }

    pub fn u8(&mut self, field: &str) -> CdrResult<u8> {
        Ok(self.take(1, 1, field)?[0])
    }

    pub fn u32(&mut self, field: &str) -> CdrResult<u32> {
        Ok(u32::from_le_bytes(self.array(field)?))
    }

    pub fn i32(&mut self, field: &str) -> CdrResult<i32> {
        Ok(i32::from_le_bytes(self.array(field)?))
    }

    pub fn f64(&mut self, field: &str) -> CdrResult<f64> {
        Ok(f64::from_le_bytes(self.array(field)?))
    }

    pub fn string(&mut self, field: &str) -> CdrResult<String> {
        let len = self.u32(field)? as usize;
        if len == 0 {
            return Ok(String::new()); // some writers omit the NUL of an empty string
        }
        let bytes = self.take(len, 1, field)?;
        let text = bytes.strip_suffix(&[0]).ok_or_else(|| format!("string `{field}` has no terminating NUL"))?;
        String::from_utf8(text.to_vec()).map_err(|_| format!("string `{field}` is not UTF-8"))
    }

    pub fn bytes(&mut self, field: &str) -> CdrResult<&'a [u8]> {
        let len = self.u32(field)? as usize;
        self.take(len, 1, field)
    }
}

/// `std_msgs/msg/Header`'s stamp, in nanoseconds; the frame id is read past.
fn header_stamp(cdr: &mut Cdr) -> CdrResult<i64> {
    let sec = cdr.i32("header.stamp.sec")?;
    let nanosec = cdr.u32("header.stamp.nanosec")?;
    cdr.string("header.frame_id")?;
    Ok(sec as i64 * 1_000_000_000 + nanosec as i64)
}

/// The header stamp of a message that starts with a `std_msgs/msg/Header` (ns).
pub fn header_stamp_of(message: &[u8]) -> CdrResult<i64> {
    header_stamp(&mut Cdr::new(message)?)
}

/// A planar pose: position in metres and yaw (rotation about z, counter-clockwise) in radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// `geometry_msgs/msg/Pose`, projected onto the ground plane (REP 103: x forward, z up).
fn pose(cdr: &mut Cdr, prefix: &str) -> CdrResult<Pose2> {
    let x = cdr.f64(&format!("{prefix}.position.x"))?;
    let y = cdr.f64(&format!("{prefix}.position.y"))?;
    cdr.f64(&format!("{prefix}.position.z"))?;
    let mut q = [0.0; 4];
    for (value, name) in q.iter_mut().zip(["x", "y", "z", "w"]) {
        *value = cdr.f64(&format!("{prefix}.orientation.{name}"))?;
    }
    let [qx, qy, qz, qw] = q;
    let norm = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
    if !(norm > 1e-9 && norm.is_finite() && x.is_finite() && y.is_finite()) {
        return Err(format!("`{prefix}` is not a finite pose with a unit quaternion"));
    }
    let yaw = (2.0 * (qw * qz + qx * qy)).atan2(1.0 - 2.0 * (qy * qy + qz * qz));
    Ok(Pose2 { x, y, yaw })
}

/// The pose message types a recording's pose topic may have, by their ROS 2 schema names.
pub const POSE_SCHEMAS: [&str; 3] =
    ["nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped"];

/// A stamped pose from any of [`POSE_SCHEMAS`].
pub fn stamped_pose(schema: &str, message: &[u8]) -> CdrResult<(i64, Pose2)> {
    let mut cdr = Cdr::new(message)?;
    let stamp = header_stamp(&mut cdr)?;
    let pose = match schema {
        "nav_msgs/msg/Odometry" => {
            cdr.string("child_frame_id")?;
            pose(&mut cdr, "pose.pose")?
        }
        "geometry_msgs/msg/PoseStamped" => pose(&mut cdr, "pose")?,
        "geometry_msgs/msg/PoseWithCovarianceStamped" => pose(&mut cdr, "pose.pose")?,
        other => return Err(format!("`{other}` is not a pose message type")),
    };
    Ok((stamp, pose))
}

/// The camera message types, by schema name.
pub const IMAGE_SCHEMAS: [&str; 2] = ["sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"];

/// A camera frame as the message holds it.
pub enum Picture<'a> {
    /// Encoded bytes (`format` is e.g. `jpeg`, or `rgb8; jpeg compressed bgr8`).
    Compressed { format: String, data: &'a [u8] },
    /// Raw pixels, `step` bytes per row.
    Raw { width: u32, height: u32, encoding: String, big_endian: bool, step: u32, data: &'a [u8] },
}

pub fn stamped_picture<'a>(schema: &str, message: &'a [u8]) -> CdrResult<(i64, Picture<'a>)> {
    let mut cdr = Cdr::new(message)?;
    let stamp = header_stamp(&mut cdr)?;
    let picture = match schema {
        "sensor_msgs/msg/CompressedImage" => {
            let format = cdr.string("format")?;
            Picture::Compressed { format, data: cdr.bytes("data")? }
        }
        "sensor_msgs/msg/Image" => {
            let height = cdr.u32("height")?;
            let width = cdr.u32("width")?;
            let encoding = cdr.string("encoding")?;
            let big_endian = cdr.u8("is_bigendian")? != 0;
            let step = cdr.u32("step")?;
            Picture::Raw { width, height, encoding, big_endian, step, data: cdr.bytes("data")? }
        }
        other => return Err(format!("`{other}` is not a camera message type")),
    };
    Ok((stamp, picture))
}

/// `std_msgs/msg/String`'s text (the segment marker's schema).
pub const TEXT_SCHEMA: &str = "std_msgs/msg/String";

pub fn text(message: &[u8]) -> CdrResult<String> {
    Cdr::new(message)?.string("data")
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A little-endian CDR writer for the tests' messages (the Python tests use the official one).
    #[derive(Default)]
    pub struct Writer(pub Vec<u8>);

    impl Writer {
        pub fn new() -> Self {
            Writer(vec![0, 1, 0, 0])
        }
        fn align(&mut self, n: usize) {
            while !(self.0.len() - 4).is_multiple_of(n) {
                self.0.push(0);
            }
        }
        pub fn u32(&mut self, v: u32) -> &mut Self {
            self.align(4);
            self.0.extend(v.to_le_bytes());
            self
        }
        pub fn i32(&mut self, v: i32) -> &mut Self {
            self.align(4);
            self.0.extend(v.to_le_bytes());
            self
        }
        pub fn f64(&mut self, v: f64) -> &mut Self {
            self.align(8);
            self.0.extend(v.to_le_bytes());
            self
        }
        pub fn string(&mut self, s: &str) -> &mut Self {
            self.u32(s.len() as u32 + 1);
            self.0.extend(s.as_bytes());
            self.0.push(0);
            self
        }
        pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
            self.u32(b.len() as u32);
            self.0.extend(b);
            self
        }
        pub fn header(&mut self, nanos: i64) -> &mut Self {
            self.i32((nanos / 1_000_000_000) as i32).u32((nanos % 1_000_000_000) as u32).string("odom")
        }
    }

    pub fn odometry(nanos: i64, x: f64, y: f64, yaw: f64) -> Vec<u8> {
        let mut w = Writer::new();
        w.header(nanos).string("base_link").f64(x).f64(y).f64(0.0);
        w.f64(0.0).f64(0.0).f64((yaw / 2.0).sin()).f64((yaw / 2.0).cos());
        for _ in 0..36 {
            w.f64(0.0);
        }
        w.0
    }

    #[test]
    fn odometry_gives_stamp_position_and_yaw() {
        let message = odometry(3_250_000_000, 1.5, -2.0, 0.7);
        let (stamp, pose) = stamped_pose("nav_msgs/msg/Odometry", &message).unwrap();
        assert_eq!(stamp, 3_250_000_000);
        assert_eq!((pose.x, pose.y), (1.5, -2.0));
        assert!((pose.yaw - 0.7).abs() < 1e-12);
    }

    #[test]
    fn big_endian_messages_decode_too() {
        let mut message = vec![0, 0, 0, 0];
        message.extend(7i32.to_be_bytes());
        message.extend(5u32.to_be_bytes());
        message.extend(1u32.to_be_bytes());
        message.push(0);
        let mut cdr = Cdr::new(&message).unwrap();
        assert_eq!(cdr.i32("a").unwrap(), 7);
        assert_eq!(cdr.u32("b").unwrap(), 5);
        assert_eq!(cdr.string("c").unwrap(), "");
    }

    #[test]
    fn a_short_message_names_the_field() {
        let mut w = Writer::new();
        w.header(0).string("jpeg").u32(100);
        let Err(err) = stamped_picture("sensor_msgs/msg/CompressedImage", &w.0) else { panic!("decoded") };
        assert!(err.contains("`data`"), "{err}");
    }
}
