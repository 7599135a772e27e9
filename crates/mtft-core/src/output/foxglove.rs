//! Foxglove 3D-panel drawings through Foxglove's SDK: predicted paths and tracked
//! objects as `foxglove.SceneUpdate` messages made of line strips, cubes and text labels,
//! protobuf-encoded with the SDK's own schema (so the Foxglove app, and any reader with the
//! published schemas, decodes them without ours).
//!
//! Positions are in metres in the frame named by `frame_id`; times are the SDK's
//! `Timestamp` (seconds clamped to 0 .. 2^32 - 1). A non-finite coordinate, which the
//! drawings cannot place, is drawn at 0.

use ::foxglove::messages::{
    self as fm, CubePrimitive, KeyValuePair, LinePrimitive, Point3, Pose, Quaternion,
    SceneEntity, SceneUpdate, TextPrimitive, Vector3,
};
use ::foxglove::Encode;

/// The schema name Foxglove looks for.
pub const SCENE_UPDATE: &str = "foxglove.SceneUpdate";

/// The frame every entity of this project is drawn in: the log's own frame.
pub const FRAME_ID: &str = "map";

/// An RGBA colour, components in 0..=1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Color(pub f64, pub f64, pub f64, pub f64);

impl From<Color> for fm::Color {
    fn from(c: Color) -> Self {
        fm::Color {
            r: f(c.0),
            g: f(c.1),
            b: f(c.2),
            a: f(c.3),
        }
    }
}

/// A finite number (non-finite values, which no drawing can place, become 0).
fn f(v: f64) -> f64 {
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

/// Seconds and nanoseconds of a time in seconds: `(sec, nsec)`, clamped to what the
/// schema allows.
pub fn sec_nsec(t: f64) -> (u64, u32) {
    if !(t.is_finite() && t > 0.0) {
        return (0, 0);
    }
    let t = t.min(u32::MAX as f64);
    let mut sec = t.floor();
    let mut nsec = ((t - sec) * 1e9).round();
    if nsec >= 1e9 {
        sec += 1.0;
        nsec -= 1e9;
    }
    (sec as u64, nsec as u32)
}

/// Nanoseconds since the epoch of the clock, for MCAP `log_time`.
pub fn nanos(t: f64) -> u64 {
    let (s, n) = sec_nsec(t);
    s * 1_000_000_000 + u64::from(n)
}

fn timestamp(t: f64) -> fm::Timestamp {
    let (sec, nsec) = sec_nsec(t);
    // sec_nsec clamps to u32's range.
    fm::Timestamp::new(u32::try_from(sec).unwrap_or(u32::MAX), nsec)
}

fn duration(t: f64) -> fm::Duration {
    let (sec, nsec) = sec_nsec(t);
    fm::Duration::new(i32::try_from(sec).unwrap_or(i32::MAX), nsec)
}

/// A pose at `(x, y, z)` turned by `yaw` about z.
fn pose(x: f64, y: f64, z: f64, yaw: f64) -> Pose {
    Pose {
        position: Some(Vector3 {
            x: f(x),
            y: f(y),
            z: f(z),
        }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: f((yaw / 2.0).sin()),
            w: f((yaw / 2.0).cos()),
        }),
    }
}

/// A line strip through `points` at height `z`, `thickness_px` screen pixels wide.
pub fn line_strip(points: &[[f64; 2]], z: f64, color: Color, thickness_px: f64) -> LinePrimitive {
    LinePrimitive {
        r#type: fm::line_primitive::Type::LineStrip as i32,
        pose: Some(pose(0.0, 0.0, 0.0, 0.0)),
        thickness: f(thickness_px),
        scale_invariant: true,
        points: points
            .iter()
            .map(|p| Point3 {
                x: f(p[0]),
                y: f(p[1]),
                z: f(z),
            })
            .collect(),
        color: Some(color.into()),
        ..LinePrimitive::default()
    }
}

/// A box centred at `(x, y, z)`, turned by `yaw` about z, of `size` (length, width,
/// height).
pub fn cube(x: f64, y: f64, z: f64, yaw: f64, size: [f64; 3], color: Color) -> CubePrimitive {
    CubePrimitive {
        pose: Some(pose(x, y, z, yaw)),
        size: Some(Vector3 {
            x: f(size[0]),
            y: f(size[1]),
            z: f(size[2]),
        }),
        color: Some(color.into()),
    }
}

/// A text label facing the camera.
pub fn text(x: f64, y: f64, z: f64, text: &str, color: Color, font_px: f64) -> TextPrimitive {
    TextPrimitive {
        pose: Some(pose(x, y, z, 0.0)),
        billboard: true,
        font_size: f(font_px),
        scale_invariant: true,
        color: Some(color.into()),
        text: text.to_string(),
    }
}

/// The primitives of one entity.
#[derive(Debug, Default)]
pub struct Entity {
    pub id: String,
    pub lines: Vec<LinePrimitive>,
    pub cubes: Vec<CubePrimitive>,
    pub texts: Vec<TextPrimitive>,
    pub metadata: Vec<(String, String)>,
}

impl Entity {
    /// The entity as of `t`, removed after `lifetime` seconds unless replaced.
    pub fn at(self, t: f64, lifetime: f64) -> SceneEntity {
        SceneEntity {
            timestamp: Some(timestamp(t)),
            frame_id: FRAME_ID.to_string(),
            id: self.id,
            lifetime: Some(duration(lifetime)),
            frame_locked: false,
            metadata: self
                .metadata
                .into_iter()
                .map(|(key, value)| KeyValuePair { key, value })
                .collect(),
            cubes: self.cubes,
            lines: self.lines,
            texts: self.texts,
            ..SceneEntity::default()
        }
    }
}

/// A SceneUpdate of `entities`, no deletions.
pub fn scene_update(entities: Vec<SceneEntity>) -> SceneUpdate {
    SceneUpdate {
        deletions: Vec::new(),
        entities,
    }
}

/// The protobuf bytes of a SceneUpdate, as the SDK encodes it.
pub fn encode(update: &SceneUpdate) -> Vec<u8> {
    let mut buf = Vec::with_capacity(update.encoded_len().unwrap_or(256));
    // Encoding into a Vec only fails when the buffer cannot grow, which aborts first.
    let _ = update.encode(&mut buf);
    buf
}

/// The SceneUpdate's schema as the SDK publishes it: (name, encoding, data), and the
/// message encoding of its messages.
pub fn scene_update_schema() -> (::foxglove::Schema, String) {
    let schema = SceneUpdate::get_schema().unwrap_or_else(|| ::foxglove::Schema {
        name: SCENE_UPDATE.to_string(),
        encoding: String::new(),
        data: Vec::new().into(),
    });
    (schema, SceneUpdate::get_message_encoding())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ::foxglove::Decode;

    #[test]
    fn times_split_into_sec_and_nsec() {
        assert_eq!(sec_nsec(1.5), (1, 500_000_000));
        assert_eq!(sec_nsec(-3.0), (0, 0));
        assert_eq!(sec_nsec(f64::NAN), (0, 0));
        assert_eq!(sec_nsec(2.9999999999), (3, 0));
        assert_eq!(sec_nsec(1e12), (u64::from(u32::MAX), 0));
        // f64 holds a time of 3e8 s to about 60 ns.
        assert!(nanos(315_971_499.025).abs_diff(315_971_499_025_000_000) < 100);
    }

    #[test]
    fn an_entity_decodes_with_the_published_schema() {
        let e = Entity {
            id: "a\"b".into(),
            lines: vec![line_strip(
                &[[1.0, 2.0], [3.0, f64::NAN]],
                0.1,
                Color(1.0, 0.0, 0.0, 1.0),
                2.0,
            )],
            cubes: vec![cube(
                1.0,
                2.0,
                0.5,
                0.3,
                [4.5, 1.8, 1.5],
                Color(0.0, 0.0, 1.0, 0.5),
            )],
            texts: vec![text(
                0.0,
                0.0,
                1.0,
                "id \u{e9}\n",
                Color(1.0, 1.0, 1.0, 1.0),
                12.0,
            )],
            metadata: vec![("k".into(), "v".into())],
        };
        let bytes = encode(&scene_update(vec![e.at(1.25, 0.5)]));
        let back = SceneUpdate::decode(bytes.as_slice()).unwrap();
        let ent = &back.entities[0];
        assert_eq!(ent.id, "a\"b");
        assert_eq!(ent.frame_id, FRAME_ID);
        let ts = ent.timestamp.unwrap();
        assert_eq!((ts.sec(), ts.nsec()), (1, 250_000_000));
        let life = ent.lifetime.unwrap();
        assert_eq!((life.sec(), life.nsec()), (0, 500_000_000));
        assert_eq!(ent.lines[0].points[1].y, 0.0, "NaN becomes 0");
        assert_eq!(ent.lines[0].points[0].z, 0.1);
        assert_eq!(ent.texts[0].text, "id \u{e9}\n");
        assert_eq!(ent.metadata[0].key, "k");
        let q = ent.cubes[0].pose.unwrap().orientation.unwrap();
        assert!((q.z - 0.15f64.sin()).abs() < 1e-12);
    }

    #[test]
    fn the_schema_is_the_sdks_protobuf_descriptor() {
        let (schema, encoding) = scene_update_schema();
        assert_eq!(schema.name, SCENE_UPDATE);
        assert_eq!(schema.encoding, "protobuf");
        assert_eq!(encoding, "protobuf");
        assert!(schema.data.len() > 1000, "a FileDescriptorSet with the primitives");
    }
}
