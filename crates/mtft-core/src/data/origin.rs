//! A scene's frame under hiding: where its origin is once target steps are hidden.
//!
//! The scene builder puts a scene's origin at its target's last observed history
//! position, so a real gap arrives the honest way: when the vehicle was not seen at the
//! prediction time, the origin is where it was last seen, and the model has to work out
//! where it is now. Hiding steps of an already centred scene (the release's training
//! and test code) keeps the origin at the true current position even when that step is
//! hidden: the model is told where the vehicle is now, which no real occlusion tells it.
//!
//! [`Origin::LastObserved`] (the default of `mtft train` and `mtft eval`) restores the
//! builder's rule after hiding: [`recentre_on_last_observed`] moves every scene so that
//! its target's last observed position (after hiding) is (0, 0). Every row of the scene
//! (the target and its neighbours, every step, missing ones included: their values are
//! ignored anyway) and the target's future move by the same offset, and the scene's
//! `mtft.scene_frames` entry, when the batch has one, moves its origin by the same offset
//! in log axes, so a prediction still maps to the same log position. A scene whose
//! target is observed at its last step is unchanged (its offset is 0); a target with no
//! observed step has no last observed position and keeps its frame.
//!
//! [`Origin::Current`] leaves the frame as the builder made it before hiding: the
//! release's protocol, kept so that its numbers stay reproducible.
//!
//! Heading alignment (`Config::align_heading`) is computed from the history when the
//! model predicts, from differences of observed positions, so it does not depend on the
//! origin; its rotation is about the origin, which is then the last observed position,
//! as for a scene with a real gap.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::batch::Batch;
use crate::data::scene::keys::SCENE_FRAMES;
use crate::error::{Error, Result};

/// Where a scene's origin is after hiding (see the module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Origin {
    /// The target's last observed position after hiding.
    LastObserved,
    /// The target's position at the prediction time, hidden or not (the release).
    #[default]
    Current,
}

impl Origin {
    pub fn name(self) -> &'static str {
        match self {
            Origin::LastObserved => "last-observed",
            Origin::Current => "current",
        }
    }

    /// One sentence for reports.
    pub fn description(self) -> &'static str {
        match self {
            Origin::LastObserved => {
                "after hiding, each scene is re-centred on its target's last observed position"
            }
            Origin::Current => {
                "the origin stays at the target's position at the prediction time, even when \
                 that step is hidden (the released protocol)"
            }
        }
    }

    /// Puts every scene of `batch` in this origin's frame (after hiding).
    pub fn apply(self, batch: &mut Batch) -> Result<()> {
        match self {
            Origin::LastObserved => recentre_on_last_observed(batch),
            Origin::Current => Ok(()),
        }
    }
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Origin {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "last-observed" | "last_observed" | "last" => Ok(Origin::LastObserved),
            "current" | "released" => Ok(Origin::Current),
            _ => Err(Error::Config(format!(
                "unknown origin `{s}` (expected last-observed or current)"
            ))),
        }
    }
}

/// The target's last observed position of each scene, `None` when it has none.
pub fn last_observed_positions(batch: &Batch) -> Vec<Option<[f32; 2]>> {
    target_last_observed(
        &batch.history,
        &batch.observed,
        &batch.scene_sizes,
        batch.history_len,
    )
}

/// [`last_observed_positions`] on plain arrays: history `[N, L, 2]`, observed `[N, L]`,
/// the target being each scene's first row.
pub fn target_last_observed(
    history: &[f32],
    observed: &[u8],
    scene_sizes: &[usize],
    history_len: usize,
) -> Vec<Option<[f32; 2]>> {
    let l = history_len;
    let mut row = 0;
    scene_sizes
        .iter()
        .map(|&size| {
            let last = (0..l).rev().find(|&s| observed[row * l + s] == 1).map(|s| {
                let i = (row * l + s) * 2;
                [history[i], history[i + 1]]
            });
            row += size;
            last
        })
        .collect()
}

/// Moves every scene so that its target's last observed position is the origin (see the
/// module doc): history rows, future and the `mtft.scene_frames` entry. Errors only when
/// the batch's `mtft.scene_frames` metadata is malformed (the arrays are left as they
/// were).
pub fn recentre_on_last_observed(batch: &mut Batch) -> Result<()> {
    let offsets = last_observed_positions(batch);
    let frames = match batch.metadata.get(SCENE_FRAMES) {
        Some(text) => {
            let mut frames: Vec<[f64; 6]> = serde_json::from_str(text).map_err(|e| {
                Error::Input(format!(
                    "metadata `{SCENE_FRAMES}` is not an array of [x0, y0, a00, a01, a10, a11]: {e}"
                ))
            })?;
            if frames.len() != offsets.len() {
                return Err(Error::Input(format!(
                    "metadata `{SCENE_FRAMES}` has {} entries for {} scenes",
                    frames.len(),
                    offsets.len()
                )));
            }
            for (f, o) in frames.iter_mut().zip(&offsets) {
                if let Some([dx, dy]) = *o {
                    // log = origin + A * (scene' + offset)
                    let (dx, dy) = (f64::from(dx), f64::from(dy));
                    f[0] += f[2] * dx + f[3] * dy;
                    f[1] += f[4] * dx + f[5] * dy;
                }
            }
            Some(frames)
        }
        None => None,
    };
    let (l, t) = (batch.history_len, batch.future_len);
    for (s, (range, offset)) in batch.scene_ranges().into_iter().zip(&offsets).enumerate() {
        let Some([dx, dy]) = *offset else { continue };
        if dx == 0.0 && dy == 0.0 {
            continue;
        }
        let shift = |xy: &mut [f32]| {
            xy[0] -= dx;
            xy[1] -= dy;
        };
        batch.history[range.start * l * 2..range.end * l * 2]
            .chunks_exact_mut(2)
            .for_each(shift);
        if let Some(f) = batch.future.as_mut() {
            f[s * t * 2..(s + 1) * t * 2]
                .chunks_exact_mut(2)
                .for_each(shift);
        }
    }
    if let Some(frames) = frames {
        let text = serde_json::to_string(&frames)
            .map_err(|e| Error::Input(format!("metadata `{SCENE_FRAMES}`: {e}")))?;
        batch.metadata.insert(SCENE_FRAMES.to_string(), text);
    }
    Ok(())
}

/// Scenes whose target's last history step is not observed.
pub fn last_step_missing(batch: &Batch) -> Vec<bool> {
    let l = batch.history_len;
    batch
        .scene_ranges()
        .into_iter()
        .map(|r| batch.observed[r.start * l + l - 1] == 0)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::heading;

    /// One scene, L = 6, T = 2: the target moves 1 m per step along x and its last 3 steps
    /// are hidden; a neighbour 4 m to the side.
    fn scene() -> Batch {
        let mut b = Batch {
            history_len: 6,
            future_len: 2,
            scene_sizes: vec![2],
            future: Some(vec![1.0, 0.0, 2.0, 0.0]),
            ..Batch::default()
        };
        for row in 0..2 {
            for s in 0..6 {
                b.history.extend([s as f32 - 5.0, 4.0 * row as f32]);
                b.observed.push(u8::from(row == 1 || s < 3));
            }
        }
        b.metadata.insert(
            SCENE_FRAMES.into(),
            "[[100.0,200.0,0.0,-1.0,1.0,0.0]]".into(),
        );
        b
    }

    #[test]
    fn the_last_three_hidden_steps_put_the_origin_on_the_fourth_last() {
        let mut b = scene();
        let before = b.clone();
        assert_eq!(last_step_missing(&b), vec![true]);
        recentre_on_last_observed(&mut b).unwrap();
        // The 4th-last step (index 2) was at (-3, 0): everything moves by (+3, 0).
        assert_eq!(&b.history[4..6], &[0.0, 0.0]);
        assert_eq!(&b.history[0..2], &[-2.0, 0.0]);
        assert_eq!(&b.history[10..12], &[3.0, 0.0], "hidden steps move too");
        assert_eq!(
            &b.history[12..14],
            &[-2.0, 4.0],
            "the neighbour moves with it"
        );
        assert_eq!(b.future.as_deref().unwrap(), &[4.0, 0.0, 5.0, 0.0]);
        assert_eq!(b.observed, before.observed);
        // Origin in log axes: (100, 200) + A * (-3, 0) with A = [[0, -1], [1, 0]].
        let frames: Vec<[f64; 6]> = serde_json::from_str(&b.metadata[SCENE_FRAMES]).unwrap();
        assert_eq!(frames[0], [100.0, 197.0, 0.0, -1.0, 1.0, 0.0]);
        // Every point maps to the same log position as before.
        let log = |f: &[f64; 6], p: &[f32]| {
            let (x, y) = (f64::from(p[0]), f64::from(p[1]));
            [f[0] + f[2] * x + f[3] * y, f[1] + f[4] * x + f[5] * y]
        };
        let old = [100.0, 200.0, 0.0, -1.0, 1.0, 0.0];
        for (p, q) in b.history.chunks(2).zip(before.history.chunks(2)) {
            assert_eq!(log(&frames[0], p), log(&old, q));
        }
        // Done again, nothing moves: the target's last observed step is the origin.
        let once = b.clone();
        recentre_on_last_observed(&mut b).unwrap();
        assert_eq!(b, once);
    }

    #[test]
    fn the_heading_does_not_depend_on_the_origin() {
        let mut b = scene();
        let h0 = heading::scene_headings(&b.history, &b.observed, &b.scene_sizes, 6);
        recentre_on_last_observed(&mut b).unwrap();
        let h1 = heading::scene_headings(&b.history, &b.observed, &b.scene_sizes, 6);
        assert_eq!(h0, h1);
    }

    #[test]
    fn observed_last_step_or_nothing_observed_keeps_the_frame() {
        let mut b = scene();
        b.observed[..6].fill(1);
        b.history[10..12].copy_from_slice(&[0.0, 0.0]);
        let before = b.clone();
        recentre_on_last_observed(&mut b).unwrap();
        assert_eq!(b.history, before.history);
        let mut b = scene();
        b.observed[..6].fill(0);
        let before = b.clone();
        recentre_on_last_observed(&mut b).unwrap();
        assert_eq!(b.history, before.history);
        let mut b = scene();
        b.metadata.insert(SCENE_FRAMES.into(), "[1]".into());
        let e = recentre_on_last_observed(&mut b).unwrap_err().to_string();
        assert!(e.contains("mtft.scene_frames"), "{e}");
        assert_eq!(Origin::Current.apply(&mut scene()).ok(), Some(()));
    }
}
