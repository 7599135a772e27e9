//! One reader per log format, each turning a file into [`Recording`](super::Recording)s
//! of tracks in metres and seconds, and the detection of a file's format.

pub mod argoverse;
pub(crate) mod csvutil;
pub mod detect;
pub mod generic;
pub mod highd;
pub mod interaction;
pub mod mcap;
pub mod ngsim;
