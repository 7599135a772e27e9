//! # mtft-core
//!
//! MTFT, the Multi-scale Temporal Fusion Transformer (the paper "Multi-scale Temporal
//! Fusion Transformer for Incomplete Vehicle Trajectory Prediction"), predicts a vehicle's
//! future positions from its past track even when steps of that track are missing,
//! without imputing them first. This crate holds the model (loading the authors' released
//! checkpoints by tensor name), training, evaluation, the track-log readers and the
//! outputs.
//!
//! The layout follows the architecture:
//! * [`model`]: the network on candle, the readable reference (the masks, the
//!   scale-masked attention, the encoder, CRMF, the interaction, the decoder;
//!   `docs/model.md` describes each); training runs it after the temporal encoder.
//! * [`infer`]: the fast engine, the same forward pass on plain f32 buffers.
//! * [`backprop`]: training's temporal encoder on plain f32 buffers, forward and a
//!   hand-written backward pass.
//! * [`Mtft`]: the model users load; it checks inputs and picks the engine ([`Engine`]).
//! * [`data`]: the log readers ([`data::readers`]), resampling, the scene builder, splits,
//!   the missing-data protocol and the preset logs call for ([`data::preset`]); [`batch`]
//!   the batch file.
//! * [`eval`]: the evaluation protocol and [`eval::metrics`]; [`baselines`]: the physics
//!   baselines (also the models' optional prior).
//! * [`output`]: CSV, JSON and MCAP (with Foxglove scenes) writers and the SVG plot.
//! * [`train`], [`weights`] (checkpoints), [`default_weights`] (where a preset's are
//!   found), [`sniff`] (what an input path holds), [`config`], [`matmul`] (gemm on
//!   strided views, shared by the fast engine and training's fused ops).

pub mod backprop;
pub mod baselines;
pub mod batch;
pub mod config;
pub mod data;
pub mod default_weights;
pub mod error;
pub mod eval;
pub mod files;
pub mod infer;
pub mod matmul;
pub mod model;
mod mtft;
pub mod output;
mod pth_guard;
pub mod rng;
pub mod sniff;
pub mod stream;
pub mod tempfiles;
pub mod train;
pub mod weights;

pub use batch::Batch;
pub use config::{Config, Preset, Variant};
pub use error::{Error, Result};
pub use model::{Inputs, Outputs};
pub use mtft::{Engine, Mtft, PREDICT_CHUNK_ROWS};
pub use weights::{LoadOptions, Storage};

pub const VERSION: &str = env!("CARGO_PKG_VERSION");
