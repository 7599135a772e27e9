//! Just enough of Foxglove's `foxglove.SceneUpdate` (JSON encoding) to draw predicted
//! paths and tracked objects in Foxglove's 3D panel: entities made of line strips,
//! cubes and text labels, with their JSON schema.
//!
//! Foxglove recognises the message by its schema name; the schema ([`scene_update_schema`])
//! describes the fields this module writes (a subset of the full SceneUpdate: no arrows,
//! spheres, cylinders, triangles or models), each written out in full (no `$ref`).
//! Times are `{"sec", "nsec"}` (seconds clamped to 0 .. 2^32 - 1), positions in metres
//! in the frame named by `frame_id`.

use std::fmt::Write as _;

use serde_json::{json, Value};

/// The schema name Foxglove looks for.
pub const SCENE_UPDATE: &str = "foxglove.SceneUpdate";

/// The frame every entity of this project is drawn in: the log's own frame.
pub const FRAME_ID: &str = "map";

/// An RGBA colour, components in 0..=1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Color(pub f64, pub f64, pub f64, pub f64);

impl Color {
    fn write(self, out: &mut String) {
        let _ = write!(
            out,
            r#"{{"r":{},"g":{},"b":{},"a":{}}}"#,
            f(self.0),
            f(self.1),
            f(self.2),
            f(self.3)
        );
    }
}

/// A finite number as JSON (non-finite values, which JSON cannot hold, become 0).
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

fn write_time(out: &mut String, t: f64) {
    let (sec, nsec) = sec_nsec(t);
    let _ = write!(out, r#"{{"sec":{sec},"nsec":{nsec}}}"#);
}

fn write_pose(out: &mut String, x: f64, y: f64, z: f64, yaw: f64) {
    let _ = write!(
        out,
        r#"{{"position":{{"x":{},"y":{},"z":{}}},"orientation":{{"x":0,"y":0,"z":{},"w":{}}}}}"#,
        f(x),
        f(y),
        f(z),
        f((yaw / 2.0).sin()),
        f((yaw / 2.0).cos())
    );
}

fn write_str(out: &mut String, s: &str) {
    out.push_str(&serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into()));
}

/// A line strip through `points` at height `z`, `thickness_px` screen pixels wide
/// (JSON text of a `foxglove.LinePrimitive`).
pub fn line_strip(points: &[[f64; 2]], z: f64, color: Color, thickness_px: f64) -> String {
    let mut o = String::with_capacity(120 + points.len() * 40);
    o.push_str(r#"{"type":0,"pose":"#);
    write_pose(&mut o, 0.0, 0.0, 0.0, 0.0);
    let _ = write!(
        o,
        r#","thickness":{},"scale_invariant":true,"points":["#,
        f(thickness_px)
    );
    for (i, p) in points.iter().enumerate() {
        if i > 0 {
            o.push(',');
        }
        let _ = write!(o, r#"{{"x":{},"y":{},"z":{}}}"#, f(p[0]), f(p[1]), f(z));
    }
    o.push_str(r#"],"color":"#);
    color.write(&mut o);
    o.push_str(r#","colors":[],"indices":[]}"#);
    o
}

/// A box centred at `(x, y, z)`, turned by `yaw` about z, of `size` (length, width,
/// height) (JSON text of a `foxglove.CubePrimitive`).
pub fn cube(x: f64, y: f64, z: f64, yaw: f64, size: [f64; 3], color: Color) -> String {
    let mut o = String::with_capacity(200);
    o.push_str(r#"{"pose":"#);
    write_pose(&mut o, x, y, z, yaw);
    let _ = write!(
        o,
        r#","size":{{"x":{},"y":{},"z":{}}},"color":"#,
        f(size[0]),
        f(size[1]),
        f(size[2])
    );
    color.write(&mut o);
    o.push('}');
    o
}

/// A text label facing the camera (JSON text of a `foxglove.TextPrimitive`).
pub fn text(x: f64, y: f64, z: f64, text: &str, color: Color, font_px: f64) -> String {
    let mut o = String::with_capacity(200);
    o.push_str(r#"{"pose":"#);
    write_pose(&mut o, x, y, z, 0.0);
    let _ = write!(
        o,
        r#","billboard":true,"font_size":{},"scale_invariant":true,"color":"#,
        f(font_px)
    );
    color.write(&mut o);
    o.push_str(r#","text":"#);
    write_str(&mut o, text);
    o.push('}');
    o
}

/// The primitives of one entity (each the JSON text of one primitive).
#[derive(Debug, Default)]
pub struct Entity {
    pub id: String,
    pub lines: Vec<String>,
    pub cubes: Vec<String>,
    pub texts: Vec<String>,
    pub metadata: Vec<(String, String)>,
}

impl Entity {
    /// The entity as of `t`, removed after `lifetime` seconds unless replaced (JSON text
    /// of a `foxglove.SceneEntity`).
    pub fn json(&self, t: f64, lifetime: f64) -> String {
        let list = |o: &mut String, name: &str, items: &[String]| {
            let _ = write!(o, r#","{name}":[{}]"#, items.join(","));
        };
        let mut o = String::with_capacity(
            300 + self
                .lines
                .iter()
                .chain(&self.cubes)
                .chain(&self.texts)
                .map(String::len)
                .sum::<usize>(),
        );
        o.push_str(r#"{"timestamp":"#);
        write_time(&mut o, t);
        let _ = write!(o, r#","frame_id":"{FRAME_ID}","id":"#);
        write_str(&mut o, &self.id);
        o.push_str(r#","lifetime":"#);
        write_time(&mut o, lifetime);
        o.push_str(r#","frame_locked":false,"metadata":["#);
        for (i, (k, v)) in self.metadata.iter().enumerate() {
            if i > 0 {
                o.push(',');
            }
            o.push_str(r#"{"key":"#);
            write_str(&mut o, k);
            o.push_str(r#","value":"#);
            write_str(&mut o, v);
            o.push('}');
        }
        o.push(']');
        list(&mut o, "arrows", &[]);
        list(&mut o, "cubes", &self.cubes);
        list(&mut o, "spheres", &[]);
        list(&mut o, "cylinders", &[]);
        list(&mut o, "lines", &self.lines);
        list(&mut o, "triangles", &[]);
        list(&mut o, "texts", &self.texts);
        list(&mut o, "models", &[]);
        o.push('}');
        o
    }
}

/// A SceneUpdate message body from entities' JSON texts, no deletions.
pub fn scene_update(entities: &[String]) -> String {
    format!(r#"{{"deletions":[],"entities":[{}]}}"#, entities.join(","))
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
    fn primitives_are_valid_json() {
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
        let v: Value = serde_json::from_str(&scene_update(&[e.json(1.25, 0.5)])).unwrap();
        let ent = &v["entities"][0];
        assert_eq!(ent["id"], "a\"b");
        assert_eq!(ent["timestamp"], json!({"sec": 1, "nsec": 250_000_000}));
        assert_eq!(ent["lines"][0]["points"][1]["y"], 0, "NaN becomes 0");
        assert_eq!(ent["texts"][0]["text"], "id \u{e9}\n");
        assert!(
            (ent["cubes"][0]["pose"]["orientation"]["z"]
                .as_f64()
                .unwrap()
                - 0.15f64.sin())
            .abs()
                < 1e-12
        );
    }

    #[test]
    fn schema_is_json_and_names_the_type() {
        let s: Value = serde_json::from_str(&scene_update_schema()).unwrap();
        assert_eq!(s["title"], SCENE_UPDATE);
        assert!(s["properties"]["entities"]["items"]["properties"]["lines"].is_object());
    }
}
