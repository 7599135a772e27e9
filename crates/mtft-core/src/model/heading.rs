//! Heading-aligned inputs: an option of ours, not of the release (`Config::align_heading`).
//!
//! The released model sees each scene in the log's axes (urban presets: map axes), and
//! learns to be indifferent to direction from random rotations during training. That
//! takes the release's 200 GPU epochs; on a CPU budget the model collapses to predicting
//! the mean future (about 0 under random rotation). A model trained with
//! `align_heading` instead sees every scene rotated about its origin so that the
//! target's last observed motion points along +x, and its predictions are rotated back.
//! The forward pass is unchanged; the rotation happens around it, in [`crate::Mtft::predict`]
//! and in training, so callers keep passing scene-frame positions.
//!
//! The heading of a scene is the direction from an earlier observed position of its
//! target (row 0) to the last observed one: the latest earlier step at least
//! [`MIN_DISPLACEMENT`] away, else the earliest observed step. Below that displacement
//! (a stationary target) the heading is undefined and the scene is not rotated.

/// Metres a target must have moved within its history for its heading to count.
pub const MIN_DISPLACEMENT: f32 = 1.0;

/// `(cos, sin)` of each scene's heading angle; `(1, 0)` when undefined.
pub fn scene_headings(
    history: &[f32],
    observed: &[u8],
    scene_sizes: &[usize],
    history_len: usize,
) -> Vec<(f32, f32)> {
    let l = history_len;
    let mut row = 0;
    scene_sizes
        .iter()
        .map(|&size| {
            let heading = target_heading(
                &history[row * l * 2..(row + 1) * l * 2],
                &observed[row * l..(row + 1) * l],
            );
            row += size;
            heading
        })
        .collect()
}

fn target_heading(history: &[f32], observed: &[u8]) -> (f32, f32) {
    let seen: Vec<usize> = (0..observed.len()).filter(|&i| observed[i] == 1).collect();
    let Some((&last, earlier)) = seen.split_last() else {
        return (1.0, 0.0);
    };
    let at = |i: usize| [history[2 * i], history[2 * i + 1]];
    let p = at(last);
    let offset = |i: usize| {
        let q = at(i);
        [p[0] - q[0], p[1] - q[1]]
    };
    let norm = |d: [f32; 2]| d[0].hypot(d[1]);
    let chosen = earlier
        .iter()
        .rev()
        .map(|&i| offset(i))
        .find(|&d| norm(d) >= MIN_DISPLACEMENT)
        .or_else(|| earlier.first().map(|&i| offset(i)));
    match chosen {
        Some(d) if norm(d) >= MIN_DISPLACEMENT && norm(d).is_finite() => {
            (d[0] / norm(d), d[1] / norm(d))
        }
        _ => (1.0, 0.0),
    }
}

/// Rotates points `[x, y, x, y, ..]` by the angle `(cos, sin)`.
pub fn rotate(points: &mut [f32], (cos, sin): (f32, f32)) {
    for xy in points.chunks_exact_mut(2) {
        let (x, y) = (xy[0], xy[1]);
        xy[0] = cos * x - sin * y;
        xy[1] = sin * x + cos * y;
    }
}

/// Rotates each scene's history rows by minus its heading (heading -> +x) and, when
/// given, its future `[B, T, 2]` likewise. Returns the headings, to rotate back.
pub fn align(
    history: &mut [f32],
    observed: &[u8],
    scene_sizes: &[usize],
    history_len: usize,
    future: Option<&mut [f32]>,
) -> Vec<(f32, f32)> {
    let headings = scene_headings(history, observed, scene_sizes, history_len);
    let l = history_len;
    let mut row = 0;
    for (&size, &(cos, sin)) in scene_sizes.iter().zip(&headings) {
        rotate(&mut history[row * l * 2..(row + size) * l * 2], (cos, -sin));
        row += size;
    }
    if let Some(future) = future {
        let per_scene = future.len() / scene_sizes.len().max(1);
        for (chunk, &(cos, sin)) in future.chunks_exact_mut(per_scene).zip(&headings) {
            rotate(chunk, (cos, -sin));
        }
    }
    headings
}

/// Undoes [`align`] on predictions `[B, T, 2]`.
pub fn restore(prediction: &mut [f32], headings: &[(f32, f32)]) {
    let per_scene = prediction.len() / headings.len().max(1);
    for (chunk, &heading) in prediction.chunks_exact_mut(per_scene).zip(headings) {
        rotate(chunk, heading);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heading_uses_latest_step_far_enough_back() {
        // Along +y, then a last small sideways step (0.54 m): the heading comes from
        // step 1, 2 m back, not from step 2.
        let history = [0.0, -3.0, 0.0, -2.0, -0.5, -0.2, 0.0, 0.0];
        let (c, s) = target_heading(&history, &[1, 1, 1, 1]);
        assert!(c.abs() < 1e-6 && (s - 1.0).abs() < 1e-6, "{c} {s}");
        // With step 1 missing, step 0 is used: still +y.
        let (c, s) = target_heading(&history, &[1, 0, 1, 1]);
        assert!(c.abs() < 1e-6 && (s - 1.0).abs() < 1e-6, "{c} {s}");
        // A hidden last step: the heading ends at step 2 instead.
        let (c, s) = target_heading(&history, &[1, 1, 1, 0]);
        let n = 0.5f32.hypot(1.8);
        assert!(
            (c + 0.5 / n).abs() < 1e-6 && (s - 1.8 / n).abs() < 1e-6,
            "{c} {s}"
        );
    }

    #[test]
    fn stationary_or_unobserved_target_is_not_rotated() {
        assert_eq!(target_heading(&[0.0, 0.0, 0.2, 0.1], &[1, 1]), (1.0, 0.0));
        assert_eq!(target_heading(&[5.0, 5.0, 0.0, 0.0], &[0, 0]), (1.0, 0.0));
        assert_eq!(target_heading(&[5.0, 5.0, 0.0, 0.0], &[0, 1]), (1.0, 0.0));
    }

    #[test]
    fn align_points_the_target_along_x_and_restore_undoes_it() {
        // Scene 0: target moving along -y (2 rows); scene 1: moving along (1, 1).
        let mut history = vec![0.0, 4.0, 0.0, 0.0, 1.0, 1.0, 2.0, 2.0, -2.0, -2.0, 0.0, 0.0];
        let observed = [1u8; 6];
        let mut future = vec![0.0, -1.0, 3.0, 3.0];
        let original = history.clone();
        let headings = align(&mut history, &observed, &[2, 1], 2, Some(&mut future));
        // Target of scene 0: from (0, 4) to (0, 0) -> now from (-4, 0) to (0, 0).
        assert!((history[0] + 4.0).abs() < 1e-6 && history[1].abs() < 1e-6);
        // Its neighbour keeps its distances: |(1,1)| and |(2,2)|.
        assert!((history[4].hypot(history[5]) - 2f32.sqrt()).abs() < 1e-6);
        // Futures: scene 0 (0, -1) ahead -> (1, 0); scene 1 (3, 3) ahead -> (4.24, 0).
        assert!((future[0] - 1.0).abs() < 1e-6 && future[1].abs() < 1e-6);
        assert!((future[2] - 18f32.sqrt()).abs() < 1e-5 && future[3].abs() < 1e-5);
        restore(&mut future, &headings);
        assert!((future[0]).abs() < 1e-6 && (future[1] + 1.0).abs() < 1e-6);
        let mut back = history.clone();
        let mut row = 0;
        for (&size, &h) in [2usize, 1].iter().zip(&headings) {
            rotate(&mut back[row * 4..(row + size) * 4], h);
            row += size;
        }
        for (a, b) in back.iter().zip(&original) {
            assert!((a - b).abs() < 1e-5);
        }
    }
}
