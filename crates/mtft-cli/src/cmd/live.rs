//! `mtft stream --foxglove ADDR`: the tracks and forecasts served live to the Foxglove
//! app by the WebSocket server of Foxglove's SDK.
//!
//! The channels are the topics of `mtft predict`'s MCAP output: `/mtft/tracks` and
//! `/mtft/predictions` in our JSON schemas, `/mtft/tracks/scene` and
//! `/mtft/predictions/scene` as the SDK's `foxglove.SceneUpdate`. The server runs on the
//! SDK's own threads and keeps at most [`BACKLOG`] messages for each client, dropping the
//! oldest, so a slow client, or one that goes away, never holds up the forecasts.

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::{anyhow, Context as _, Result};
use foxglove::messages::SceneUpdate;
use foxglove::{Channel, Context, RawChannel, Schema, WebSocketServer, WebSocketServerHandle};
use mtft_core::data::readers::mcap::{TrackFrame, SCHEMA_JSON, SCHEMA_NAME, TOPIC};
use mtft_core::output::{
    frame_scene, foxglove::nanos, Predictions, PREDICTIONS_SCENE_TOPIC, PREDICTIONS_TOPIC,
    PREDICTION_SCHEMA_JSON, PREDICTION_SCHEMA_NAME, TRACKS_SCENE_TOPIC,
};

/// Messages queued for one client before the oldest are dropped.
pub const BACKLOG: usize = 256;

/// Moves shorter than this (metres) keep a box's last heading: a standing vehicle's
/// position jitter says nothing about where it points.
const MIN_MOVE: f64 = 0.2;

/// The running server and its channels.
pub struct Live {
    /// Owns the channels' bindings to the server: dropping it disconnects them.
    _context: Arc<Context>,
    server: Option<WebSocketServerHandle>,
    tracks: Arc<RawChannel>,
    predictions: Arc<RawChannel>,
    tracks_scene: Channel<SceneUpdate>,
    predictions_scene: Channel<SceneUpdate>,
    recording: String,
    /// Each object's position and heading at the frame that last named it, for the
    /// boxes' headings; only the ids of the latest frame are kept.
    last: HashMap<String, ([f64; 2], f64)>,
    last_time: Option<f64>,
}

impl std::fmt::Debug for Live {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Live")
            .field("recording", &self.recording)
            .finish_non_exhaustive()
    }
}

impl Live {
    /// Starts the server on `addr` (`HOST:PORT`; port 0 picks a free one).
    pub fn start(addr: &str, recording: &str) -> Result<Self> {
        let (host, port) = addr
            .rsplit_once(':')
            .and_then(|(h, p)| Some((h.trim_matches(['[', ']']), p.parse::<u16>().ok()?)))
            .filter(|(h, _)| !h.is_empty())
            .ok_or_else(|| {
                super::inputs::Exit::usage(format!(
                    "--foxglove: `{addr}` is not HOST:PORT (for example 127.0.0.1:8765)"
                ))
            })?;
        let ctx = Context::new();
        let raw = |topic: &str, name: &str, schema: &'static str| {
            ctx.channel_builder(topic)
                .message_encoding("json")
                .schema(Schema::new(name, "jsonschema", schema.as_bytes()))
                .build_raw()
                .with_context(|| format!("cannot open the Foxglove channel {topic}"))
        };
        let tracks = raw(TOPIC, SCHEMA_NAME, SCHEMA_JSON)?;
        let predictions = raw(
            PREDICTIONS_TOPIC,
            PREDICTION_SCHEMA_NAME,
            PREDICTION_SCHEMA_JSON,
        )?;
        let tracks_scene = ctx.channel_builder(TRACKS_SCENE_TOPIC).build();
        let predictions_scene = ctx.channel_builder(PREDICTIONS_SCENE_TOPIC).build();
        let server = WebSocketServer::new()
            .name(format!("mtft stream {}", mtft_core::VERSION))
            .bind(host, port)
            .context(&ctx)
            .message_backlog_size(BACKLOG)
            .start_blocking()
            .map_err(|e| anyhow!("--foxglove: cannot serve on {addr}: {e}"))?;
        Ok(Self {
            _context: ctx,
            server: Some(server),
            tracks,
            predictions,
            tracks_scene,
            predictions_scene,
            recording: recording.to_string(),
            last: HashMap::new(),
            last_time: None,
        })
    }

    /// The port served on.
    pub fn port(&self) -> u16 {
        self.server.as_ref().map_or(0, WebSocketServerHandle::port)
    }

    /// Publishes one accepted frame: its message and its boxes.
    pub fn frame(&mut self, frame: &TrackFrame) {
        let ns = nanos(frame.timestamp);
        self.tracks.log_with_meta(
            frame.to_json().as_bytes(),
            foxglove::PartialMetadata::with_log_time(ns),
        );
        // A box stays until the next frame replaces it (or for a second at the first).
        let lifetime = self
            .last_time
            .map_or(1.0, |t| (frame.timestamp - t).clamp(0.0, 10.0) * 1.5);
        let last = std::mem::take(&mut self.last);
        let mut now = HashMap::with_capacity(frame.objects.len());
        let scene = frame_scene(&self.recording, frame, lifetime, |id, xy| {
            let yaw = match last.get(id) {
                Some(&(p, yaw)) if (xy[0] - p[0]).hypot(xy[1] - p[1]) < MIN_MOVE => yaw,
                Some(&(p, _)) => (xy[1] - p[1]).atan2(xy[0] - p[0]),
                None => 0.0,
            };
            now.insert(id.to_string(), (xy, yaw));
            yaw
        });
        self.last = now;
        self.last_time = Some(frame.timestamp);
        self.tracks_scene.log_with_time(&scene, ns);
    }

    /// Publishes one forecast: the prediction message and its drawing, shown until the
    /// horizon's end unless the next forecast replaces it.
    pub fn forecast(&self, message: &str, predictions: &Predictions, time: f64) {
        let ns = nanos(time);
        self.predictions.log_with_meta(
            message.as_bytes(),
            foxglove::PartialMetadata::with_log_time(ns),
        );
        let idx: Vec<usize> = (0..predictions.scenes.len()).collect();
        let horizon = predictions.future_len as f64 / predictions.rate_hz;
        let scene = predictions.prediction_scene(time, horizon, &idx);
        self.predictions_scene.log_with_time(&scene, ns);
    }
}

/// How long the end of a stream waits for the clients' close handshakes: a client that
/// never reads would otherwise keep the program from exiting.
const CLOSE_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

impl Drop for Live {
    fn drop(&mut self) {
        if let Some(server) = self.server.take() {
            let stopping = server.stop();
            let (tx, rx) = std::sync::mpsc::channel();
            std::thread::spawn(move || {
                stopping.wait_blocking();
                let _ = tx.send(());
            });
            let _ = rx.recv_timeout(CLOSE_WAIT);
        }
    }
}
