//! `mtft stream --foxglove`: a WebSocket client on the loopback address, speaking the
//! Foxglove protocol through the SDK's own message types, receives every frame and
//! forecast; the drawings decode with the SDK's published SceneUpdate schema; a client
//! that never reads or goes away does not hold up the forecasts.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use base64::Engine as _;
use foxglove::messages::SceneUpdate;
use foxglove::ws_protocol::client::{Subscribe, Subscription};
use foxglove::ws_protocol::server::ServerMessage;
use foxglove::ws_protocol::JsonMessage as _;
use foxglove::{Decode, Encode};
use serde_json::Value;
use tungstenite::client::IntoClientRequest;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

type Socket = WebSocket<MaybeTlsStream<TcpStream>>;

/// `vehicles` cars driving side by side at 10 m/s, sampled at 10 Hz for `frames` frames:
/// one `mtft.TrackFrame` JSON line per frame.
fn frames(vehicles: usize, frames: usize) -> Vec<String> {
    (0..frames)
        .map(|f| {
            let t = 100.0 + f as f64 * 0.1;
            let objects: Vec<Value> = (0..vehicles)
                .map(|v| {
                    serde_json::json!({
                        "id": format!("car{v}"), "x": 10.0 * (t - 100.0) + v as f64,
                        "y": 4.0 * v as f64, "type": "car"
                    })
                })
                .collect();
            serde_json::json!({"timestamp": t, "objects": objects}).to_string()
        })
        .collect()
}

/// A running `mtft stream --foxglove 127.0.0.1:0`, the port it serves on, its stderr
/// lines and its stdout (read as it comes, so that the stream never waits on a pipe).
struct Server {
    child: Child,
    stdin: Option<ChildStdin>,
    port: u16,
    stderr: mpsc::Receiver<String>,
    stdout: std::thread::JoinHandle<String>,
}

impl Server {
    /// Waits for the exit: its success and the forecasts printed.
    fn finish(mut self) -> (bool, String) {
        let ok = self.child.wait().unwrap().success();
        (ok, self.stdout.join().unwrap())
    }
}

fn start(extra: &[&str]) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_mtft"))
        .args(["stream", "--foxglove", "127.0.0.1:0", "-m", "kf-cv"])
        .args(extra)
        .env(
            "MTFT_MODELS",
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models"),
        )
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run mtft stream");
    let (tx, rx) = mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let line = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("the server's address on stderr");
    let port = line
        .strip_prefix("foxglove: serving on ws://127.0.0.1:")
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("unexpected first line: {line}"));
    let stdin = child.stdin.take();
    let mut out = child.stdout.take().unwrap();
    let stdout = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut out, &mut s);
        s
    });
    Server {
        child,
        stdin,
        port,
        stderr: rx,
        stdout,
    }
}

fn connect(port: u16) -> Socket {
    let mut request = format!("ws://127.0.0.1:{port}")
        .into_client_request()
        .unwrap();
    request
        .headers_mut()
        .insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().unwrap());
    let (socket, response) = tungstenite::connect(request).expect("connect on loopback");
    assert_eq!(
        response.headers()["sec-websocket-protocol"],
        "foxglove.sdk.v1"
    );
    if let MaybeTlsStream::Plain(s) = socket.get_ref() {
        s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    }
    socket
}

/// An advertised channel: topic, message encoding, schema name and encoding, schema.
#[derive(Debug)]
struct Advertised {
    topic: String,
    encoding: String,
    schema_name: String,
    schema_encoding: String,
    schema: String,
}

/// Reads until the four channels are advertised, then subscribes to all of them:
/// subscription id to channel.
fn subscribe(socket: &mut Socket) -> HashMap<u32, Advertised> {
    let mut channels: HashMap<u64, Advertised> = HashMap::new();
    while channels.len() < 4 {
        let Message::Text(text) = socket.read().expect("server message") else {
            continue;
        };
        if let ServerMessage::Advertise(a) = ServerMessage::parse_json(&text).unwrap() {
            for c in a.channels {
                channels.insert(
                    c.id,
                    Advertised {
                        topic: c.topic.to_string(),
                        encoding: c.encoding.to_string(),
                        schema_name: c.schema_name.to_string(),
                        schema_encoding: c.schema_encoding.unwrap_or_default().to_string(),
                        schema: c.schema.to_string(),
                    },
                );
            }
        }
    }
    let subs: Vec<(u32, u64)> = channels.keys().zip(1..).map(|(&c, s)| (s, c)).collect();
    let msg = Subscribe::new(subs.iter().map(|&(s, c)| Subscription::new(s, c)));
    socket.send(Message::text(msg.to_string())).unwrap();
    subs.into_iter()
        .map(|(s, c)| (s, channels.remove(&c).unwrap()))
        .collect()
}

fn feed(stdin: &mut ChildStdin, lines: &[String]) {
    for l in lines {
        writeln!(stdin, "{l}").unwrap();
    }
    stdin.flush().unwrap();
}

#[test]
fn a_loopback_client_receives_every_frame_and_forecast_in_foxglove_schemas() {
    let mut server = start(&["--backlog", "all"]);
    let mut socket = connect(server.port);
    let subs = subscribe(&mut socket);
    let topics: Vec<&str> = {
        let mut t: Vec<&str> = subs.values().map(|a| a.topic.as_str()).collect();
        t.sort();
        t
    };
    assert_eq!(
        topics,
        [
            "/mtft/predictions",
            "/mtft/predictions/scene",
            "/mtft/tracks",
            "/mtft/tracks/scene"
        ]
    );
    // The drawings' schema is the SDK's published protobuf descriptor of SceneUpdate;
    // our two channels carry our JSON schemas.
    let published = SceneUpdate::get_schema().unwrap();
    for a in subs.values() {
        if a.topic.ends_with("/scene") {
            assert_eq!(
                (a.encoding.as_str(), a.schema_name.as_str()),
                ("protobuf", "foxglove.SceneUpdate")
            );
            assert_eq!(a.schema_encoding, "protobuf");
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(&a.schema)
                .unwrap();
            assert_eq!(bytes, published.data.as_ref(), "{}", a.topic);
        } else {
            assert_eq!((a.encoding.as_str(), a.schema_encoding.as_str()), ("json", "jsonschema"));
            let schema: Value = serde_json::from_str(&a.schema).unwrap();
            assert!(schema["properties"].is_object(), "{}", a.topic);
        }
    }
    // The subscription takes effect on the server's side of the socket.
    std::thread::sleep(Duration::from_millis(500));

    let (vehicles, n) = (3, 40);
    let input = frames(vehicles, n);
    let mut stdin = server.stdin.take().unwrap();
    feed(&mut stdin, &input);
    let last_time = 100.0 + (n - 1) as f64 * 0.1;
    let mut received: HashMap<String, Vec<Vec<u8>>> = HashMap::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        assert!(Instant::now() < deadline, "the last forecast never came");
        let Message::Binary(data) = socket.read().expect("a message") else {
            continue;
        };
        let ServerMessage::MessageData(m) = ServerMessage::parse_binary(&data).unwrap() else {
            continue;
        };
        let topic = subs[&m.subscription_id].topic.clone();
        // The last frame's drawing is the last message the stream publishes.
        let done = topic == "/mtft/predictions/scene"
            && SceneUpdate::decode(&m.data[..]).unwrap().entities[0]
                .timestamp
                .is_some_and(|t| t.sec() == 103 && t.nsec() > 800_000_000);
        received.entry(topic).or_default().push(m.data.to_vec());
        if done {
            break;
        }
    }
    drop(stdin);
    let (ok, stdout) = server.finish();
    assert!(ok);
    let printed: Vec<Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();

    // Every forecast printed was served, the same message.
    let served: Vec<Value> = received["/mtft/predictions"]
        .iter()
        .map(|d| serde_json::from_slice(d).unwrap())
        .collect();
    assert_eq!(served.len(), printed.len());
    assert_eq!(served, printed);
    // Every frame was served as sent, and drawn as one box per vehicle.
    let tracks: Vec<Value> = received["/mtft/tracks"]
        .iter()
        .map(|d| serde_json::from_slice(d).unwrap())
        .collect();
    assert_eq!(tracks.len(), n);
    for (got, sent) in tracks.iter().zip(&input) {
        let sent: Value = serde_json::from_str(sent).unwrap();
        assert_eq!(got["timestamp"], sent["timestamp"]);
        assert_eq!(got["objects"], sent["objects"]);
    }
    let boxes = &received["/mtft/tracks/scene"];
    assert_eq!(boxes.len(), n);
    let last = SceneUpdate::decode(boxes[n - 1].as_slice()).unwrap();
    assert_eq!(last.entities.len(), vehicles);
    let e = &last.entities[0];
    assert_eq!((e.id.as_str(), e.frame_id.as_str()), ("stream/car0", "map"));
    let p = e.cubes[0].pose.unwrap().position.unwrap();
    assert!((p.x - 10.0 * (last_time - 100.0)).abs() < 1e-9 && p.y == 0.0);
    // The cars drive along +x: no turn.
    assert!(e.cubes[0].pose.unwrap().orientation.unwrap().z.abs() < 1e-9);
    // One drawing per forecast: the history and one line per model for each target.
    let drawings = &received["/mtft/predictions/scene"];
    assert_eq!(drawings.len(), printed.len());
    for (d, p) in drawings.iter().zip(&printed) {
        let d = SceneUpdate::decode(d.as_slice()).unwrap();
        let targets = p["targets"].as_array().unwrap();
        assert_eq!(d.entities.len(), targets.len());
        let ts = d.entities[0].timestamp.unwrap();
        let t = f64::from(ts.sec()) + f64::from(ts.nsec()) * 1e-9;
        assert!((t - p["timestamp"].as_f64().unwrap()).abs() < 1e-6);
        // kf-cv's path ends where the model says, 3 s ahead.
        let line = d.entities[0].lines.last().unwrap();
        let end = line.points.last().unwrap();
        let want = targets[0]["predictions"][0]["points"].as_array().unwrap().last().unwrap();
        assert!((end.x - want["x"].as_f64().unwrap()).abs() < 1e-9);
    }
}

#[test]
fn a_client_that_never_reads_or_leaves_does_not_stall_the_forecasts() {
    let mut server = start(&["--backlog", "all", "-q"]);
    // One client subscribes and never reads again, another leaves after a message.
    let mut stalled = connect(server.port);
    subscribe(&mut stalled);
    let mut leaving = connect(server.port);
    subscribe(&mut leaving);
    std::thread::sleep(Duration::from_millis(300));
    // 50 vehicles for a minute at 10 Hz: tens of MB of messages, far more than a
    // socket's buffers hold.
    let n = 600;
    let input = frames(50, n);
    let mut stdin = server.stdin.take().unwrap();
    let writer = std::thread::spawn(move || feed(&mut stdin, &input));
    while !matches!(leaving.read(), Ok(Message::Binary(_))) {}
    drop(leaving);
    let start = Instant::now();
    writer.join().unwrap();
    let errors = std::mem::replace(&mut server.stderr, mpsc::channel().1);
    let (ok, stdout) = server.finish();
    assert!(ok);
    assert_eq!(stdout.lines().count(), n);
    assert!(
        start.elapsed() < Duration::from_secs(120),
        "{:?}",
        start.elapsed()
    );
    let errors: Vec<String> = errors.try_iter().collect();
    assert!(errors.is_empty(), "{errors:?}");
    drop(stalled);
}

#[test]
fn a_bad_address_is_a_usage_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_mtft"))
        .args(["stream", "--foxglove", "localhost", "-m", "kf-cv"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("HOST:PORT"), "{err}");
}
