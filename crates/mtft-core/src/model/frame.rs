//! Frame changes around the forward pass, options of ours recorded in the config
//! (`Config::recentre`, `Config::mirror_average`); the network itself is unchanged.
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
//!
//! Positions are `[x, y, x, y, ..]` with 0 at missing steps; missing steps stay 0.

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
    let mut row = 0;
    scene_sizes
        .iter()
        .map(|&size| {
            let target = &observed[row * l..(row + 1) * l];
            let offset = match target.iter().rposition(|&o| o == 1) {
                Some(i) => [history[(row * l + i) * 2], history[(row * l + i) * 2 + 1]],
                None => [0.0, 0.0],
            };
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
            row += size;
            offset
        })
        .collect()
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
    fn mirroring_negates_y_only_and_twice_is_identity() {
        let mut points = vec![1.0, 2.0, -3.0, 4.0];
        mirror(&mut points);
        assert_eq!(points, vec![1.0, -2.0, -3.0, -4.0]);
        mirror(&mut points);
        assert_eq!(points, vec![1.0, 2.0, -3.0, 4.0]);
    }
}
