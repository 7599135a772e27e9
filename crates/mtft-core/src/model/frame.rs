//! What happens around the forward pass, options of ours recorded in the config
//! (`Config::recentre`, `Config::mirror_average`, `Config::still_baseline`); the network
//! itself is unchanged.
//!
//! * Re-centring: a model trained with the origin at its target's last observed
//!   position (`mtft train --origin last-observed`) has only ever seen scenes in that
//!   frame. A caller's scene may be in another one: the release's protocol keeps the
//!   origin at a hidden target's true current position, and a log's scene may be in map
//!   axes. Each scene is moved so that its target's last observed position is (0, 0),
//!   predicted, and the prediction moved back, so the forecast moves with the scene.
//! * Mirroring: `y -> -y` in the frame the network sees (after heading alignment, so a
//!   heading-aligned scene stays aligned). Without a map nothing in a scene says which
//!   side of the road is which, so the network's forecast of the mirror image, mirrored
//!   back, is as good a forecast as the direct one, and their mean errs less than either.
//! * Still targets: a target slower than [`STILL_SPEED`] over its observed history is
//!   outside what a model trained on moving targets has seen ([`still_scenes`]); a model
//!   with `Config::still_baseline` forecasts it by that baseline instead.
//!
//! Positions are `[x, y, x, y, ..]` with 0 at missing steps; missing steps stay 0.

use crate::baselines::Baseline;
use crate::data::origin::target_last_observed;

/// Speed (m/s) below which a target counts as still: from its first to its last observed
/// history position, about 1 m over a 2 s history.
pub const STILL_SPEED: f32 = 0.5;

/// Moves every scene so that its target's (row 0) last observed position is the
/// origin: every observed position of the scene's rows moves by the same offset.
/// Returns each scene's offset (the target's last observed position; 0 for a target
/// with no observed step), for [`restore_offsets`].
pub fn recentre(
    history: &mut [f32],
    observed: &[u8],
    scene_sizes: &[usize],
    history_len: usize,
) -> Vec<[f32; 2]> {
    let l = history_len;
    let last = target_last_observed(history, observed, scene_sizes, l);
    scenes(scene_sizes)
        .zip(last)
        .map(|((row, size), last)| {
            let offset = last.unwrap_or([0.0, 0.0]);
            let rows = row * l..(row + size) * l;
            for (xy, &o) in history[rows.start * 2..rows.end * 2]
                .chunks_exact_mut(2)
                .zip(&observed[rows])
            {
                if o == 1 {
                    xy[0] -= offset[0];
                    xy[1] -= offset[1];
                }
            }
            offset
        })
        .collect()
}

/// Each scene's first row (its target) and its number of rows, in order.
fn scenes(scene_sizes: &[usize]) -> impl Iterator<Item = (usize, usize)> + '_ {
    scene_sizes.iter().scan(0, |row, &size| {
        let first = *row;
        *row += size;
        Some((first, size))
    })
}

/// Undoes [`recentre`] on predictions `[B, T, 2]`.
pub fn restore_offsets(prediction: &mut [f32], offsets: &[[f32; 2]]) {
    let per_scene = prediction.len() / offsets.len().max(1);
    for (chunk, offset) in prediction.chunks_exact_mut(per_scene).zip(offsets) {
        for xy in chunk.chunks_exact_mut(2) {
            xy[0] += offset[0];
            xy[1] += offset[1];
        }
    }
}

/// Whether each scene's target (row 0) is still: at least two observed steps, and its
/// displacement from the first to the last observed one over their time apart is below
/// [`STILL_SPEED`]. A target seen once has no speed and is not still.
pub fn still_scenes(
    history: &[f32],
    observed: &[u8],
    scene_sizes: &[usize],
    history_len: usize,
    rate_hz: f64,
) -> Vec<bool> {
    let l = history_len;
    scenes(scene_sizes)
        .map(|(row, _)| {
            let target = &observed[row * l..(row + 1) * l];
            let at = |i: usize| {
                let k = (row * l + i) * 2;
                [history[k], history[k + 1]]
            };
            match (
                target.iter().position(|&o| o == 1),
                target.iter().rposition(|&o| o == 1),
            ) {
                (Some(first), Some(last)) if last > first => {
                    let (p, q) = (at(first), at(last));
                    let seconds = (last - first) as f64 / rate_hz;
                    (((q[0] - p[0]).hypot(q[1] - p[1])) as f64) < STILL_SPEED as f64 * seconds
                }
                _ => false,
            }
        })
        .collect()
}

/// Each scene's baseline forecast `[T, 2]` when its target is still ([`still_scenes`]),
/// else `None`; the moving targets are not forecast.
pub fn still_forecasts(
    baseline: &dyn Baseline,
    history: &[f32],
    observed: &[u8],
    scene_sizes: &[usize],
    history_len: usize,
    rate_hz: f64,
    future_len: usize,
) -> Vec<Option<Vec<f32>>> {
    let l = history_len;
    let still = still_scenes(history, observed, scene_sizes, l, rate_hz);
    scenes(scene_sizes)
        .zip(still)
        .map(|((row, _), still)| {
            still.then(|| {
                let mut path = vec![0.0; 2 * future_len];
                baseline.predict_track(
                    &history[row * l * 2..(row + 1) * l * 2],
                    &observed[row * l..(row + 1) * l],
                    rate_hz,
                    &mut path,
                );
                path
            })
        })
        .collect()
}

/// The scenes of a batch for which `keep` holds, in order, as a batch of their own.
#[derive(Debug)]
pub struct Kept {
    pub history: Vec<f32>,
    pub observed: Vec<u8>,
    pub scene_sizes: Vec<usize>,
}

/// Copies out the scenes `b` with `keep(b)` (rows `[x, y]` per step, `history_len` steps).
pub fn keep_scenes(
    history: &[f32],
    observed: &[u8],
    scene_sizes: &[usize],
    history_len: usize,
    keep: impl Fn(usize) -> bool,
) -> Kept {
    let l = history_len;
    let mut kept = Kept {
        history: Vec::new(),
        observed: Vec::new(),
        scene_sizes: Vec::new(),
    };
    for (_, (row, size)) in scenes(scene_sizes).enumerate().filter(|(b, _)| keep(*b)) {
        kept.history
            .extend_from_slice(&history[row * l * 2..(row + size) * l * 2]);
        kept.observed
            .extend_from_slice(&observed[row * l..(row + size) * l]);
        kept.scene_sizes.push(size);
    }
    kept
}

/// Every scene's forecast `[T, 2]` in order: its own where it has one, else the next of
/// `others` (the forecasts of the scenes without one, in order).
pub fn merge_forecasts(own: Vec<Option<Vec<f32>>>, others: &[f32], future_len: usize) -> Vec<f32> {
    let mut others = others.chunks_exact(2 * future_len);
    let mut merged = Vec::with_capacity(own.len() * 2 * future_len);
    for path in own {
        match path {
            Some(path) => merged.extend(path),
            None => merged.extend_from_slice(others.next().unwrap_or(&[])),
        }
    }
    merged
}

/// Mirrors points `[x, y, x, y, ..]` across the x axis (`y -> -y`); its own inverse.
pub fn mirror(points: &mut [f32]) {
    points.iter_mut().skip(1).step_by(2).for_each(|y| *y = -*y);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recentring_moves_each_scene_to_its_targets_last_observed_position() {
        // Two scenes of L = 3: the first has a target last seen at step 1 and a
        // neighbour; the second's target was never observed.
        let mut history = vec![
            1.0, 2.0, 3.0, 5.0, 0.0, 0.0, // target, step 2 missing
            10.0, 10.0, 0.0, 0.0, 13.0, 15.0, // neighbour, step 1 missing
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, // target of scene 2, unobserved
        ];
        let observed = [1, 1, 0, 1, 0, 1, 0, 0, 0];
        let offsets = recentre(&mut history, &observed, &[2, 1], 3);
        assert_eq!(offsets, vec![[3.0, 5.0], [0.0, 0.0]]);
        assert_eq!(
            history,
            vec![
                -2.0, -3.0, 0.0, 0.0, 0.0, 0.0, //
                7.0, 5.0, 0.0, 0.0, 10.0, 10.0, //
                0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            ]
        );
        let mut prediction = vec![1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0];
        restore_offsets(&mut prediction, &offsets);
        assert_eq!(prediction, vec![4.0, 6.0, 5.0, 7.0, 1.0, 1.0, 2.0, 2.0]);
    }

    #[test]
    fn a_target_slower_than_half_a_metre_a_second_is_still() {
        // L = 4 at 10 Hz: 0.1 m over 0.3 s (0.33 m/s) is still, 0.2 m over 0.3 s
        // (0.67 m/s) is not; one observed step has no speed; a gap counts its time.
        let history = [
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, // still
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, // moving
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0, 5.0, // seen once
            0.0, 0.0, 9.0, 9.0, 9.0, 9.0, 0.12, 0.0, // 0.12 m over 0.3 s, middle missing
        ];
        let observed = [1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 1, 1, 0, 0, 1];
        let still = still_scenes(&history, &observed, &[1, 1, 1, 1], 4, 10.0);
        assert_eq!(still, vec![true, false, false, true]);
    }

    #[test]
    fn kept_scenes_and_their_forecasts_merge_back_in_order() {
        // Three scenes of 1, 2 and 1 rows, one step each; the middle one has its own path.
        let history = [1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5];
        let observed = [1, 1, 0, 1];
        let own = [None, Some(vec![9.0, 9.5]), None];
        let kept = keep_scenes(&history, &observed, &[1, 2, 1], 1, |b| own[b].is_none());
        assert_eq!(kept.history, [1.0, 1.5, 4.0, 4.5]);
        assert_eq!(kept.observed, [1, 1]);
        assert_eq!(kept.scene_sizes, [1, 1]);
        let merged = merge_forecasts(own.to_vec(), &[1.0, 1.0, 4.0, 4.0], 1);
        assert_eq!(merged, [1.0, 1.0, 9.0, 9.5, 4.0, 4.0]);
    }

    #[test]
    fn mirroring_negates_y_only_and_twice_is_identity() {
        let mut points = vec![1.0, 2.0, -3.0, 4.0];
        mirror(&mut points);
        assert_eq!(points, vec![1.0, -2.0, -3.0, -4.0]);
        mirror(&mut points);
        assert_eq!(points, vec![1.0, 2.0, -3.0, 4.0]);
    }
}
