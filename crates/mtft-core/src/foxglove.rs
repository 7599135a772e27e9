//! Just enough of Foxglove's `foxglove.SceneUpdate` (JSON encoding) to draw predicted
//! paths and tracked objects in Foxglove's 3D panel: entities made of line strips,
//! cubes and text labels, with their JSON schema.
//!
//! Foxglove recognises the message by its schema name; the schema ([`scene_update_schema`])
//! describes the fields this module writes (a subset of the full SceneUpdate: no arrows,
//! spheres, cylinders, triangles or models), each written out in full (no `$ref`).
//! Times are `{"sec", "nsec"}` (seconds clamped to 0 .. 2^32 - 1), positions in metres
//! in the frame named by `frame_id`.

use serde_json::{json, Value};

/// The schema name Foxglove looks for.
pub const SCENE_UPDATE: &str = "foxglove.SceneUpdate";

/// The frame every entity of this project is drawn in: the log's own frame.
pub const FRAME_ID: &str = "map";

/// An RGBA colour, components in 0..=1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Color(pub f64, pub f64, pub f64, pub f64);

impl Color {
    fn json(self) -> Value {
        json!({"r": self.0, "g": self.1, "b": self.2, "a": self.3})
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

pub fn time(t: f64) -> Value {
    let (sec, nsec) = sec_nsec(t);
    json!({"sec": sec, "nsec": nsec})
}

/// A non-negative duration.
pub fn duration(d: f64) -> Value {
    time(d)
}

fn pose(x: f64, y: f64, z: f64, yaw: f64) -> Value {
    json!({
        "position": {"x": x, "y": y, "z": z},
        "orientation": {"x": 0.0, "y": 0.0, "z": (yaw / 2.0).sin(), "w": (yaw / 2.0).cos()}
    })
}

/// A line strip through `points` at height `z`, `thickness_px` screen pixels wide.
pub fn line_strip(points: &[[f64; 2]], z: f64, color: Color, thickness_px: f64) -> Value {
    json!({
        "type": 0,
        "pose": pose(0.0, 0.0, 0.0, 0.0),
        "thickness": thickness_px,
        "scale_invariant": true,
        "points": points.iter().map(|p| json!({"x": p[0], "y": p[1], "z": z})).collect::<Vec<_>>(),
        "color": color.json(),
        "colors": [],
        "indices": [],
    })
}

/// A box centred at `(x, y, z)`, turned by `yaw` about z, of `size` (length, width, height).
pub fn cube(x: f64, y: f64, z: f64, yaw: f64, size: [f64; 3], color: Color) -> Value {
    json!({
        "pose": pose(x, y, z, yaw),
        "size": {"x": size[0], "y": size[1], "z": size[2]},
        "color": color.json(),
    })
}

/// A text label facing the camera.
pub fn text(x: f64, y: f64, z: f64, text: &str, color: Color, font_px: f64) -> Value {
    json!({
        "pose": pose(x, y, z, 0.0),
        "billboard": true,
        "font_size": font_px,
        "scale_invariant": true,
        "color": color.json(),
        "text": text,
    })
}

/// The primitives of one entity.
#[derive(Debug, Default)]
pub struct Entity {
    pub id: String,
    pub lines: Vec<Value>,
    pub cubes: Vec<Value>,
    pub texts: Vec<Value>,
    pub metadata: Vec<(String, String)>,
}

impl Entity {
    /// The entity as of `t`, removed after `lifetime` seconds unless replaced.
    pub fn json(&self, t: f64, lifetime: f64) -> Value {
        json!({
            "timestamp": time(t),
            "frame_id": FRAME_ID,
            "id": self.id,
            "lifetime": duration(lifetime),
            "frame_locked": false,
            "metadata": self.metadata.iter().map(|(k, v)| json!({"key": k, "value": v})).collect::<Vec<_>>(),
            "arrows": [],
            "cubes": self.cubes,
            "spheres": [],
            "cylinders": [],
            "lines": self.lines,
            "triangles": [],
            "texts": self.texts,
            "models": [],
        })
    }
}

/// A SceneUpdate message body: the entities, no deletions.
pub fn scene_update(entities: Vec<Value>) -> Value {
    json!({"deletions": [], "entities": entities})
}

fn number(description: &str) -> Value {
    json!({"type": "number", "description": description})
}

fn object(title: &str, description: &str, properties: Value) -> Value {
    json!({"title": title, "description": description, "type": "object", "properties": properties})
}

fn array(items: Value, description: &str) -> Value {
    json!({"type": "array", "items": items, "description": description})
}

fn time_schema(description: &str) -> Value {
    json!({
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}
        }
    })
}

fn vector3(title: &str, description: &str) -> Value {
    object(
        title,
        description,
        json!({"x": number("x"), "y": number("y"), "z": number("z")}),
    )
}

fn color_schema(description: &str) -> Value {
    object(
        "foxglove.Color",
        description,
        json!({
            "r": number("Red value between 0 and 1"),
            "g": number("Green value between 0 and 1"),
            "b": number("Blue value between 0 and 1"),
            "a": number("Alpha value between 0 and 1")
        }),
    )
}

fn pose_schema(description: &str) -> Value {
    object(
        "foxglove.Pose",
        description,
        json!({
            "position": vector3("foxglove.Vector3", "Position, metres"),
            "orientation": object(
                "foxglove.Quaternion",
                "Orientation",
                json!({"x": number("x"), "y": number("y"), "z": number("z"), "w": number("w")})
            )
        }),
    )
}

fn empty_array(description: &str) -> Value {
    json!({"type": "array", "items": {"type": "object"}, "description": description})
}

/// The JSON schema of the messages [`scene_update`] builds.
pub fn scene_update_schema() -> String {
    let line = object(
        "foxglove.LinePrimitive",
        "Points connected by lines",
        json!({
            "type": {
                "title": "foxglove.LineType",
                "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST",
                "oneOf": [
                    {"title": "LINE_STRIP", "const": 0},
                    {"title": "LINE_LOOP", "const": 1},
                    {"title": "LINE_LIST", "const": 2}
                ]
            },
            "pose": pose_schema("Origin of the points"),
            "thickness": number("Line thickness"),
            "scale_invariant": {"type": "boolean", "description": "Thickness in screen pixels (true) or metres (false)"},
            "points": array(vector3("foxglove.Point3", "A point"), "Points along the line"),
            "color": color_schema("Colour of the whole line"),
            "colors": array(color_schema("Per-point colour"), "Per-point colours (unused: empty)"),
            "indices": array(json!({"type": "integer", "minimum": 0}), "Indices into points (unused: empty)")
        }),
    );
    let cube = object(
        "foxglove.CubePrimitive",
        "A box",
        json!({
            "pose": pose_schema("Centre and orientation of the box"),
            "size": vector3("foxglove.Vector3", "Size along each axis, metres"),
            "color": color_schema("Colour of the box")
        }),
    );
    let text = object(
        "foxglove.TextPrimitive",
        "A text label",
        json!({
            "pose": pose_schema("Position of the text"),
            "billboard": {"type": "boolean", "description": "Always face the camera"},
            "font_size": number("Font size"),
            "scale_invariant": {"type": "boolean", "description": "Font size in screen pixels"},
            "color": color_schema("Colour of the text"),
            "text": {"type": "string", "description": "Text"}
        }),
    );
    let entity = object(
        "foxglove.SceneEntity",
        "A visual element made of primitives sharing one frame",
        json!({
            "timestamp": time_schema("Timestamp of the entity"),
            "frame_id": {"type": "string", "description": "Frame of reference"},
            "id": {"type": "string", "description": "Identifier; replaces an earlier entity with the same id on the topic"},
            "lifetime": time_schema("Removed this long after timestamp unless replaced (0: never)"),
            "frame_locked": {"type": "boolean", "description": "Follow frame_id as it moves"},
            "metadata": array(
                object("foxglove.KeyValuePair", "A key and its value", json!({
                    "key": {"type": "string", "description": "Key"},
                    "value": {"type": "string", "description": "Value"}
                })),
                "Metadata of the entity"
            ),
            "arrows": empty_array("Arrow primitives (unused)"),
            "cubes": array(cube, "Cube primitives"),
            "spheres": empty_array("Sphere primitives (unused)"),
            "cylinders": empty_array("Cylinder primitives (unused)"),
            "lines": array(line, "Line primitives"),
            "triangles": empty_array("Triangle list primitives (unused)"),
            "texts": array(text, "Text primitives"),
            "models": empty_array("Model primitives (unused)")
        }),
    );
    let deletion = object(
        "foxglove.SceneEntityDeletion",
        "Removes earlier entities",
        json!({
            "timestamp": time_schema("Only entities earlier than this are deleted"),
            "type": {
                "title": "foxglove.SceneEntityDeletionType",
                "description": "0 MATCHING_ID, 1 ALL",
                "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]
            },
            "id": {"type": "string", "description": "Id to delete for MATCHING_ID"}
        }),
    );
    let schema = json!({
        "title": SCENE_UPDATE,
        "description": "An update to the entities of a 3D scene (the subset of fields mtft writes)",
        "type": "object",
        "properties": {
            "deletions": array(deletion, "Entities to delete"),
            "entities": array(entity, "Entities to add or replace")
        }
    });
    serde_json::to_string_pretty(&schema).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_split_into_sec_and_nsec() {
        assert_eq!(sec_nsec(1.5), (1, 500_000_000));
        assert_eq!(sec_nsec(-3.0), (0, 0));
        assert_eq!(sec_nsec(f64::NAN), (0, 0));
        assert_eq!(sec_nsec(2.9999999999), (3, 0));
        // f64 holds a time of 3e8 s to about 60 ns.
        assert!(nanos(315_971_499.025).abs_diff(315_971_499_025_000_000) < 100);
    }

    #[test]
    fn schema_is_json_and_names_the_type() {
        let s: Value = serde_json::from_str(&scene_update_schema()).unwrap();
        assert_eq!(s["title"], SCENE_UPDATE);
        assert!(s["properties"]["entities"]["items"]["properties"]["lines"].is_object());
    }
}
