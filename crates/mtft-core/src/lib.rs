//! # mtft-core
//!
//! MTFT, the Multi-scale Temporal Fusion Transformer (the paper "Multi-scale Temporal
//! Fusion Transformer for Incomplete Vehicle Trajectory Prediction"), predicts a vehicle's
//! future positions from its past track even when steps of that track are missing,
//! without imputing them first. This crate holds the model on candle tensors (loading the
//! authors' released checkpoints by tensor name), the batch file format, and (in later
//! modules) training, metrics, baselines and the track-log readers.
//!
//! The forward pass follows the released `FMSTF` class exactly (`docs/model.md`):
//! [`masks`] (scale and observation masks), [`attention`] (scale-masked multi-head
//! attention, MAH), [`encoder`], [`crmf`] (continuity-representation-guided multi-scale
//! fusion), [`interaction`], [`decoder`], assembled in [`model`]; [`infer`] is the same
//! forward pass on plain buffers for prediction (via [`matmul`]).

pub mod attention;
pub mod baselines;
pub mod batch;
pub mod config;
pub mod crmf;
pub mod data;
pub mod decoder;
pub mod encoder;
pub mod error;
pub mod eval;
pub mod foxglove;
pub mod fused;
pub mod heading;
pub mod infer;
pub mod interaction;
pub mod masks;
pub mod matmul;
pub mod metrics;
pub mod model;
pub mod nn;
pub mod output;
pub mod panels;
pub mod plot;
pub mod rng;
pub mod train;
pub mod weights;

pub use batch::Batch;
pub use config::{Config, Preset, Variant};
pub use error::{Error, Result};
pub use model::{Inputs, Mtft, Outputs};
pub use weights::{LoadOptions, Storage};

pub const VERSION: &str = env!("CARGO_PKG_VERSION");
