//! Physics baselines for `mtft eval --model cv|kf-cv|kf-ca`.
//!
//! Each predicts a target from its own history only (no neighbours, no map), in the
//! batch's frame (metres, relative to the target's last observed position). History step
//! `i = 0..L-1` lies at `(i - (L-1)) / rate` seconds and future step `t = 1..T` at
//! `t / rate`, so a gap at the end of the history is extrapolated across, not ignored.
//! Missing steps are skipped (whatever they hold); so are observed steps that are not
//! finite, which keeps every output finite.
//!
//! * [`ConstantVelocity`]: the displacement between the last two observed steps, per step,
//!   carried on. One observed step: stand still there. None: zeros (the frame's origin).
//! * [`KalmanFilter`]: a linear Kalman filter with a constant-velocity (state position,
//!   velocity) or constant-acceleration (position, velocity, acceleration) model per axis,
//!   predicting through missing steps without an update, then extrapolating T steps. See
//!   [`KalmanParams`] for the noise model and its defaults.

use nalgebra::{SMatrix, SVector};
use std::fmt;

use crate::batch::Batch;
use crate::error::{Error, Result};

/// A model-free predictor of one target track.
pub trait Baseline: fmt::Debug + Send + Sync {
    /// The `--model` name.
    fn name(&self) -> &'static str;

    /// Predicts one track: `history` `[L, 2]`, `observed` `[L]` (non-zero = observed),
    /// `out` `[T, 2]` overwritten with the future positions.
    ///
    /// # Panics
    /// If `history.len() != 2 * observed.len()`, `out.len()` is odd, or `rate_hz` is not
    /// a positive finite number.
    fn predict_track(&self, history: &[f32], observed: &[u8], rate_hz: f64, out: &mut [f32]);

    /// Predicts the target (row 0) of every scene of `batch`: `[B, T, 2]`.
    ///
    /// Errors when the batch is inconsistent, `rate_hz` is not positive, or an observed
    /// target position is not finite.
    fn predict_targets(&self, batch: &Batch, rate_hz: f64, future_len: usize) -> Result<Vec<f32>> {
        batch.validate()?;
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(Error::Config(format!(
                "rate must be a positive number of Hz, got {rate_hz}"
            )));
        }
        let l = batch.history_len;
        for (scene, range) in batch.scene_ranges().into_iter().enumerate() {
            let row = range.start;
            let history = &batch.history[row * l * 2..(row + 1) * l * 2];
            let observed = &batch.observed[row * l..(row + 1) * l];
            for (i, (p, &o)) in history.chunks_exact(2).zip(observed).enumerate() {
                if o != 0 && !(p[0].is_finite() && p[1].is_finite()) {
                    return Err(Error::Input(format!(
                        "scene {scene}: target position at history step {i} is ({}, {}), \
                         observed but not finite",
                        p[0], p[1]
                    )));
                }
            }
        }
        Ok(target_paths(
            self,
            &batch.history,
            &batch.observed,
            &batch.scene_sizes,
            l,
            rate_hz,
            future_len,
        ))
    }
}

/// `baseline`'s path `[B, T, 2]` for the target (first row) of each scene of a batch given
/// as arrays (`history [N, l, 2]`, `observed [N, l]`, already checked against
/// `scene_sizes`). It is also a model's physics prior ([`crate::config::Config::prior`]).
pub fn target_paths<B: Baseline + ?Sized>(
    baseline: &B,
    history: &[f32],
    observed: &[u8],
    scene_sizes: &[usize],
    l: usize,
    rate_hz: f64,
    future_len: usize,
) -> Vec<f32> {
    let t2 = future_len * 2;
    let mut out = vec![0.0f32; scene_sizes.len() * t2];
    let mut row = 0;
    for (path, &size) in out.chunks_exact_mut(t2).zip(scene_sizes) {
        baseline.predict_track(
            &history[row * l * 2..(row + 1) * l * 2],
            &observed[row * l..(row + 1) * l],
            rate_hz,
            path,
        );
        row += size;
    }
    out
}

fn check_track(history: &[f32], observed: &[u8], rate_hz: f64, out: &[f32]) {
    assert_eq!(
        history.len(),
        2 * observed.len(),
        "history must be [L, 2] for observed [L]"
    );
    assert_eq!(out.len() % 2, 0, "out must be [T, 2]");
    assert!(
        rate_hz.is_finite() && rate_hz > 0.0,
        "rate must be positive, got {rate_hz}"
    );
}

/// The observed steps with finite positions: `(step, [x, y])` in f64.
fn observations<'a>(
    history: &'a [f32],
    observed: &'a [u8],
) -> impl DoubleEndedIterator<Item = (usize, [f64; 2])> + 'a {
    history
        .chunks_exact(2)
        .zip(observed)
        .enumerate()
        .filter(|(_, (p, &o))| o != 0 && p[0].is_finite() && p[1].is_finite())
        .map(|(i, (p, _))| (i, [f64::from(p[0]), f64::from(p[1])]))
}

/// Constant velocity from the last two observed steps (see the module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ConstantVelocity;

impl Baseline for ConstantVelocity {
    fn name(&self) -> &'static str {
        BaselineKind::Cv.name()
    }

    fn predict_track(&self, history: &[f32], observed: &[u8], rate_hz: f64, out: &mut [f32]) {
        check_track(history, observed, rate_hz, out);
        let now = observed.len() as f64 - 1.0;
        let mut obs = observations(history, observed).rev();
        let (pos, vel) = match (obs.next(), obs.next()) {
            (None, _) => ([0.0; 2], [0.0; 2]),
            (Some((_, p)), None) => (p, [0.0; 2]),
            (Some((i2, p2)), Some((i1, p1))) => {
                // Velocity in metres per step; the rate cancels out.
                let gap = (i2 - i1) as f64;
                let v = [(p2[0] - p1[0]) / gap, (p2[1] - p1[1]) / gap];
                let ahead = now - i2 as f64;
                ([p2[0] + v[0] * ahead, p2[1] + v[1] * ahead], v)
            }
        };
        for (t, o) in out.chunks_exact_mut(2).enumerate() {
            let steps = (t + 1) as f64;
            o[0] = (pos[0] + vel[0] * steps) as f32;
            o[1] = (pos[1] + vel[1] * steps) as f32;
        }
    }
}

/// The state of [`KalmanFilter`], per axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MotionModel {
    /// Position and velocity; white-noise acceleration.
    ConstantVelocity,
    /// Position, velocity and acceleration; white-noise jerk.
    ConstantAcceleration,
}

/// Noise model of [`KalmanFilter`]; the same for both axes, which are independent.
///
/// Process noise is continuous white noise of spectral density `process_noise` on the
/// highest derivative of the state (acceleration for CV, in m²/s³; jerk for CA, in m²/s⁵),
/// discretised exactly at `dt = 1 / rate`, so the same parameters suit 5 Hz and 10 Hz:
/// CV `Q = q [[dt³/3, dt²/2], [dt²/2, dt]]`; CA `Q = q [[dt⁵/20, dt⁴/8, dt³/6],
/// [dt⁴/8, dt³/3, dt²/2], [dt³/6, dt²/2, dt]]`.
///
/// Initialisation at the first observed step: position = that observation with the
/// measurement variance, velocity 0 with a wide standard deviation (so the next
/// observations set it), acceleration 0 with a physical one (so two or three close
/// observations do not produce a wild acceleration).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KalmanParams {
    /// Standard deviation of an observed position, per axis, metres.
    pub measurement_std_m: f64,
    /// Spectral density of the white noise (see above).
    pub process_noise: f64,
    /// Prior standard deviation of the velocity, m/s.
    pub initial_velocity_std: f64,
    /// Prior standard deviation of the acceleration, m/s² (CA only; unused by CV).
    pub initial_acceleration_std: f64,
}

impl KalmanParams {
    /// Defaults for vehicles, the same at 5 Hz and 10 Hz (Q follows dt):
    /// * measurement 0.5 m (between drone data such as highD, about 0.1 m, and the
    ///   jitter of video or on-board tracking such as raw NGSIM and Argoverse);
    /// * CV: q = 5 m²/s³ (unmodelled changes of velocity of about 2.2 m/s in a second:
    ///   braking, turning);
    /// * CA: q = 0.1 m²/s⁵ and a prior acceleration of 0 ± 1 m/s²: an acceleration
    ///   extrapolated over 3-5 s does harm unless it is well supported by the history;
    /// * prior velocity 0 ± 50 m/s (covers highway speeds: nearly uninformative).
    ///
    /// Chosen on a small grid (measurement 0.1-1 m, q 0.1-10) on 294 Argoverse 1.1
    /// sequences and smoothed NGSIM I-80 car-following tracks; every setting near these
    /// gave similar errors, and KF-CV's ADE on Argoverse was well below CV's.
    pub fn default_for(motion: MotionModel) -> Self {
        let (process_noise, initial_acceleration_std) = match motion {
            MotionModel::ConstantVelocity => (5.0, 0.0),
            MotionModel::ConstantAcceleration => (0.1, 1.0),
        };
        KalmanParams {
            measurement_std_m: 0.5,
            process_noise,
            initial_velocity_std: 50.0,
            initial_acceleration_std,
        }
    }

    fn validate(&self) -> Result<()> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if ok(self.measurement_std_m)
            && ok(self.process_noise)
            && ok(self.initial_velocity_std)
            && ok(self.initial_acceleration_std)
        {
            Ok(())
        } else {
            Err(Error::Config(format!(
                "Kalman filter noise parameters must be finite and >= 0, got {self:?}"
            )))
        }
    }
}

/// Kalman filter baseline (see the module doc and [`KalmanParams`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KalmanFilter {
    motion: MotionModel,
    params: KalmanParams,
}

impl KalmanFilter {
    /// Errors when a parameter is negative or not finite.
    pub fn new(motion: MotionModel, params: KalmanParams) -> Result<Self> {
        params.validate()?;
        Ok(KalmanFilter { motion, params })
    }

    /// Constant-velocity state with the default noise.
    pub fn cv() -> Self {
        let m = MotionModel::ConstantVelocity;
        KalmanFilter {
            motion: m,
            params: KalmanParams::default_for(m),
        }
    }

    /// Constant-acceleration state with the default noise.
    pub fn ca() -> Self {
        let m = MotionModel::ConstantAcceleration;
        KalmanFilter {
            motion: m,
            params: KalmanParams::default_for(m),
        }
    }

    pub fn motion(&self) -> MotionModel {
        self.motion
    }

    pub fn params(&self) -> &KalmanParams {
        &self.params
    }
}

impl Baseline for KalmanFilter {
    fn name(&self) -> &'static str {
        match self.motion {
            MotionModel::ConstantVelocity => BaselineKind::KfCv.name(),
            MotionModel::ConstantAcceleration => BaselineKind::KfCa.name(),
        }
    }

    fn predict_track(&self, history: &[f32], observed: &[u8], rate_hz: f64, out: &mut [f32]) {
        check_track(history, observed, rate_hz, out);
        let dt = 1.0 / rate_hz;
        let p = &self.params;
        let q = p.process_noise;
        let r = p.measurement_std_m * p.measurement_std_m;
        match self.motion {
            MotionModel::ConstantVelocity => {
                let f = SMatrix::<f64, 2, 2>::new(1.0, dt, 0.0, 1.0);
                let (d2, d3) = (dt * dt, dt * dt * dt);
                let qm = SMatrix::<f64, 2, 2>::new(d3 / 3.0, d2 / 2.0, d2 / 2.0, dt) * q;
                let prior = SVector::<f64, 2>::new(r, p.initial_velocity_std.powi(2));
                filter_track(&f, &qm, &prior, r, history, observed, out);
            }
            MotionModel::ConstantAcceleration => {
                let (d2, d3, d4, d5) = (dt * dt, dt.powi(3), dt.powi(4), dt.powi(5));
                #[rustfmt::skip]
                let f = SMatrix::<f64, 3, 3>::new(
                    1.0, dt, d2 / 2.0,
                    0.0, 1.0, dt,
                    0.0, 0.0, 1.0,
                );
                #[rustfmt::skip]
                let qm = SMatrix::<f64, 3, 3>::new(
                    d5 / 20.0, d4 / 8.0, d3 / 6.0,
                    d4 / 8.0, d3 / 3.0, d2 / 2.0,
                    d3 / 6.0, d2 / 2.0, dt,
                ) * q;
                let prior = SVector::<f64, 3>::new(
                    r,
                    p.initial_velocity_std.powi(2),
                    p.initial_acceleration_std.powi(2),
                );
                filter_track(&f, &qm, &prior, r, history, observed, out);
            }
        }
    }
}

/// Runs the filter over the history and extrapolates `out.len() / 2` steps.
///
/// The axes share F, Q, R and the observation times, so they share the covariance P and
/// the gain K: the state is one S x 2 matrix (a column per axis) and P one S x S matrix.
/// This is exactly the 2S-dimensional filter with block-diagonal matrices, at a quarter of
/// the cost. The measurement picks the position, row 0.
fn filter_track<const S: usize>(
    f: &SMatrix<f64, S, S>,
    q: &SMatrix<f64, S, S>,
    prior_variance: &SVector<f64, S>,
    r: f64,
    history: &[f32],
    observed: &[u8],
    out: &mut [f32],
) {
    let mut obs = observations(history, observed);
    let Some((first, z)) = obs.next() else {
        out.fill(0.0);
        return;
    };
    let mut x = SMatrix::<f64, S, 2>::zeros();
    x[(0, 0)] = z[0];
    x[(0, 1)] = z[1];
    let mut p = SMatrix::<f64, S, S>::from_diagonal(prior_variance);
    let identity = SMatrix::<f64, S, S>::identity();
    let mut step = first;
    for (i, z) in obs {
        // Predict through the missing steps (no update there), then update at step i.
        while step < i {
            x = f * x;
            p = f * p * f.transpose() + q;
            step += 1;
        }
        let innovation = [z[0] - x[(0, 0)], z[1] - x[(0, 1)]];
        let s = p[(0, 0)] + r;
        if s <= 0.0 {
            // Zero measurement and state noise: nothing to learn from a perfect
            // prediction, and no division by zero.
            continue;
        }
        let k: SVector<f64, S> = p.column(0) / s;
        for a in 0..2 {
            for j in 0..S {
                x[(j, a)] += k[j] * innovation[a];
            }
        }
        // Joseph form: stays symmetric and positive semi-definite.
        let mut kh = SMatrix::<f64, S, S>::zeros();
        kh.set_column(0, &k);
        let a = identity - kh;
        p = a * p * a.transpose() + k * k.transpose() * r;
    }
    // From the last observation to the last history step, then the future.
    let now = observed.len() - 1;
    while step < now {
        x = f * x;
        step += 1;
    }
    for o in out.chunks_exact_mut(2) {
        x = f * x;
        o[0] = x[(0, 0)] as f32;
        o[1] = x[(0, 1)] as f32;
    }
}

pub use crate::config::BaselineKind;

impl BaselineKind {
    /// The baseline with its default parameters.
    pub fn build(self) -> Box<dyn Baseline> {
        match self {
            BaselineKind::Cv => Box::new(ConstantVelocity),
            BaselineKind::KfCv => Box::new(KalmanFilter::cv()),
            BaselineKind::KfCa => Box::new(KalmanFilter::ca()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;
    use proptest::prelude::*;

    /// History `[L, 2]` of `pos(seconds)` sampled at `rate`, the last step at 0 s, and the
    /// true future `[T, 2]`, in f64.
    fn track(
        l: usize,
        t: usize,
        rate: f64,
        pos: impl Fn(f64) -> [f64; 2],
    ) -> (Vec<f32>, Vec<[f64; 2]>) {
        let hist = (0..l)
            .flat_map(|i| pos((i as f64 - (l - 1) as f64) / rate).map(|v| v as f32))
            .collect();
        let fut = (1..=t).map(|j| pos(j as f64 / rate)).collect();
        (hist, fut)
    }

    fn max_error(out: &[f32], truth: &[[f64; 2]]) -> f64 {
        out.chunks_exact(2)
            .zip(truth)
            .map(|(o, y)| (f64::from(o[0]) - y[0]).hypot(f64::from(o[1]) - y[1]))
            .fold(0.0, f64::max)
    }

    fn predict(m: &dyn Baseline, hist: &[f32], obs: &[u8], rate: f64, t: usize) -> Vec<f32> {
        let mut out = vec![f32::NAN; t * 2];
        m.predict_track(hist, obs, rate, &mut out);
        out
    }

    /// Gaps inside and at the end of the history: steps 1, 2, 5, 8, 9 and the last.
    fn gappy(l: usize) -> Vec<u8> {
        (0..l)
            .map(|i| u8::from(![1, 2, 5, 8, 9, l - 1].contains(&i)))
            .collect()
    }

    const CV_POS: fn(f64) -> [f64; 2] = |s| [25.0 * s, -0.8 * s];
    const CA_POS: fn(f64) -> [f64; 2] = |s| [25.0 * s + 0.75 * s * s, -0.8 * s + 0.15 * s * s];

    fn hand_filter(motion: MotionModel) -> KalmanFilter {
        // Unit noise, no process noise, 1 Hz: the arithmetic stays small.
        let params = KalmanParams {
            measurement_std_m: 1.0,
            process_noise: 0.0,
            initial_velocity_std: 1.0,
            initial_acceleration_std: 1.0,
        };
        KalmanFilter::new(motion, params).unwrap()
    }

    #[test]
    fn kalman_cv_by_hand() {
        let kf = hand_filter(MotionModel::ConstantVelocity);
        // x0 = (0, 0), P0 = diag(1, 1); predict with F = [[1, 1], [0, 1]]:
        // P = F P0 F^T = [[2, 1], [1, 1]]; S = 2 + 1 = 3; K = (2/3, 1/3).
        // z = 3 (x axis): x = (2, 1) -> future 3, 4. z = -6 (y axis): x = (-4, -2) -> -6, -8.
        let out = predict(&kf, &[0.0, 0.0, 3.0, -6.0], &[1, 1], 1.0, 2);
        assert_eq!(out, [3.0, -6.0, 4.0, -8.0]);
        // Gap at step 1 (its value is ignored): two predictions, P = [[5, 2], [2, 1]];
        // S = 6; K = (5/6, 1/3); z = 3: x = (2.5, 1) -> future 3.5, 4.5.
        let out = predict(
            &kf,
            &[0.0, 0.0, f32::NAN, 99.0, 3.0, 0.0],
            &[1, 0, 1],
            1.0,
            2,
        );
        assert_eq!(out, [3.5, 0.0, 4.5, 0.0]);
        // Trailing gap: as the first case up to step 1 (x = (2, 1)), then step 2 is
        // predicted without update (3) and the future is 4, 5.
        let out = predict(&kf, &[0.0, 0.0, 3.0, 0.0, -50.0, 7.0], &[1, 1, 0], 1.0, 2);
        assert_eq!(out, [4.0, 0.0, 5.0, 0.0]);
    }

    #[test]
    fn kalman_ca_by_hand() {
        let kf = hand_filter(MotionModel::ConstantAcceleration);
        // P0 = I, F = [[1, 1, 1/2], [0, 1, 1], [0, 0, 1]]: P = F F^T =
        // [[9/4, 3/2, 1/2], [3/2, 2, 1], [1/2, 1, 1]]; S = 13/4; K = (9, 6, 2) / 13.
        // z = 3: x = (27, 18, 6) / 13. Future: p1 = (27 + 18 + 3) / 13 = 48/13,
        // v1 = 24/13, p2 = (48 + 24 + 3) / 13 = 75/13.
        let out = predict(&kf, &[0.0, 0.0, 3.0, 0.0], &[1, 1], 1.0, 2);
        assert!((f64::from(out[0]) - 48.0 / 13.0).abs() < 1e-6, "{out:?}");
        assert!((f64::from(out[2]) - 75.0 / 13.0).abs() < 1e-6, "{out:?}");
        assert_eq!((out[1], out[3]), (0.0, 0.0));
    }

    #[test]
    fn cv_is_exact_on_constant_velocity_with_gaps() {
        for (rate, l, t) in [(5.0, 15, 25), (10.0, 20, 30)] {
            let (hist, fut) = track(l, t, rate, CV_POS);
            let out = predict(&ConstantVelocity, &hist, &gappy(l), rate, t);
            // f32 rounding of positions up to 125 m only.
            assert!(max_error(&out, &fut) < 1e-4, "{out:?}");
        }
    }

    #[test]
    fn cv_with_one_or_no_observation() {
        let hist = [9.0, 9.0, -5.0, 1.0, 9.0, 9.0];
        assert_eq!(
            predict(&ConstantVelocity, &hist, &[0, 1, 0], 5.0, 2),
            [-5.0, 1.0, -5.0, 1.0]
        );
        assert_eq!(
            predict(&ConstantVelocity, &hist, &[0, 0, 0], 5.0, 2),
            [0.0; 4]
        );
        // The Kalman filters agree: no velocity without two observations.
        for m in [KalmanFilter::cv(), KalmanFilter::ca()] {
            assert_eq!(
                predict(&m, &hist, &[0, 1, 0], 5.0, 2),
                [-5.0, 1.0, -5.0, 1.0]
            );
            assert_eq!(predict(&m, &hist, &[0, 0, 0], 5.0, 2), [0.0; 4]);
        }
    }

    #[test]
    fn kf_cv_converges_on_constant_velocity_with_gaps() {
        for (rate, l, t) in [(5.0, 15, 25), (10.0, 20, 30)] {
            let (hist, fut) = track(l, t, rate, CV_POS);
            let err = max_error(
                &predict(&KalmanFilter::cv(), &hist, &gappy(l), rate, t),
                &fut,
            );
            // The wide velocity prior (0 +- 50 m/s) is forgotten after a few updates.
            assert!(err < 0.01, "{rate} Hz: {err} m");
            // More history, less error: the initial velocity error decays.
            let (hist, _) = track(3 * l, t, rate, CV_POS);
            let long = max_error(
                &predict(&KalmanFilter::cv(), &hist, &gappy(3 * l), rate, t),
                &fut,
            );
            assert!(
                long < err / 10.0,
                "{rate} Hz: {long} m after {} steps, {err} m after {l}",
                3 * l
            );
        }
    }

    #[test]
    fn kf_ca_follows_constant_acceleration() {
        // a = (1.5, 0.3) m/s². Measured here: at 5 Hz, L = 15 (9 observed), the last
        // error is 6.0 m (defaults), 0.22 m (0.1 m noise), 0.08 m (defaults, 3L); CV 21.5,
        // KF-CV 23.8. At 10 Hz, L = 20: 5.6, 0.26, 0.07; CV 7.6, KF-CV 9.1.
        for (rate, l, t) in [(5.0, 15, 25), (10.0, 20, 30)] {
            let (hist, fut) = track(l, t, rate, CA_POS);
            let obs = gappy(l);
            let ca = max_error(&predict(&KalmanFilter::ca(), &hist, &obs, rate, t), &fut);
            let cv = max_error(&predict(&ConstantVelocity, &hist, &obs, rate, t), &fut);
            let kf_cv = max_error(&predict(&KalmanFilter::cv(), &hist, &obs, rate, t), &fut);
            // The defaults doubt an acceleration seen through 0.5 m of noise for 2-3 s
            // (on purpose, see KalmanParams), yet still beat both CV models.
            assert!(
                ca < 0.8 * cv.min(kf_cv),
                "{rate} Hz: CA {ca} m, CV {cv} m, KF-CV {kf_cv} m"
            );
            // With noise as low as the track's (drone-grade), or a longer history, the
            // acceleration is learnt.
            let mut p = KalmanParams::default_for(MotionModel::ConstantAcceleration);
            p.measurement_std_m = 0.1;
            let fine = KalmanFilter::new(MotionModel::ConstantAcceleration, p).unwrap();
            let err = max_error(&predict(&fine, &hist, &obs, rate, t), &fut);
            assert!(err < 0.5, "{rate} Hz, 0.1 m noise: {err} m");
            let (hist, _) = track(3 * l, t, rate, CA_POS);
            let err = max_error(
                &predict(&KalmanFilter::ca(), &hist, &gappy(3 * l), rate, t),
                &fut,
            );
            assert!(err < 0.2, "{rate} Hz, {} steps: {err} m", 3 * l);
        }
    }

    #[test]
    fn kf_cv_averages_measurement_noise() {
        // Constant velocity seen with 0.3 m noise: CV extrapolates the noise of its last
        // two points, the filter averages it out. Compare mean FDE over 200 tracks.
        let mut rng = SplitMix64::new(11);
        let mut gauss = || {
            let (u, v) = (1.0 - rng.next_unit(), rng.next_unit());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let (rate, l, t) = (5.0, 15, 25);
        let (mut cv, mut kf) = (0.0, 0.0);
        for _ in 0..200 {
            let (clean, fut) = track(l, t, rate, CV_POS);
            let hist: Vec<f32> = clean.iter().map(|&v| v + (0.3 * gauss()) as f32).collect();
            let obs = vec![1u8; l];
            let last = |out: Vec<f32>| {
                (f64::from(out[2 * t - 2]) - fut[t - 1][0])
                    .hypot(f64::from(out[2 * t - 1]) - fut[t - 1][1])
            };
            cv += last(predict(&ConstantVelocity, &hist, &obs, rate, t)) / 200.0;
            kf += last(predict(&KalmanFilter::cv(), &hist, &obs, rate, t)) / 200.0;
        }
        assert!(kf < 0.5 * cv, "mean FDE: KF-CV {kf} m, CV {cv} m");
    }

    #[test]
    fn degenerate_histories_are_finite() {
        for m in BaselineKind::ALL.map(BaselineKind::build) {
            // L = 1, observed: stand still there.
            assert_eq!(
                predict(m.as_ref(), &[2.0, 3.0], &[1], 10.0, 3),
                [2.0, 3.0, 2.0, 3.0, 2.0, 3.0]
            );
            // All missing, the slots holding garbage.
            let hist = [f32::NAN, f32::INFINITY, 1e30, -1e30];
            assert_eq!(predict(m.as_ref(), &hist, &[0, 0], 10.0, 2), [0.0; 4]);
            // An observed but non-finite step is skipped like a missing one.
            let out = predict(m.as_ref(), &[f32::NAN, 0.0, 1.0, 1.0], &[1, 1], 10.0, 2);
            assert_eq!(out, [1.0; 4], "{}", m.name());
            // T = 0.
            assert!(predict(m.as_ref(), &[0.0, 0.0], &[1], 5.0, 0).is_empty());
        }
    }

    fn two_scenes() -> Batch {
        // Scene 0: target moving +1 m per step along x, one neighbour; scene 1: a lone
        // target seen once at (2, -1). L = 3.
        Batch {
            history: vec![
                -2.0,
                0.0,
                -1.0,
                0.0,
                0.0,
                0.0, // scene 0 target
                f32::NAN,
                5.0,
                5.0,
                5.0,
                5.0,
                5.0, // scene 0 neighbour
                f32::NAN,
                f32::NAN,
                2.0,
                -1.0,
                7.0,
                7.0, // scene 1 target
            ],
            observed: vec![1, 1, 1, 0, 1, 1, 0, 1, 0],
            scene_sizes: vec![2, 1],
            history_len: 3,
            ..Batch::default()
        }
    }

    #[test]
    fn targets_of_a_batch() {
        let b = two_scenes();
        let out = ConstantVelocity.predict_targets(&b, 5.0, 2).unwrap();
        assert_eq!(out, [1.0, 0.0, 2.0, 0.0, 2.0, -1.0, 2.0, -1.0]);
        for kind in BaselineKind::ALL {
            let out = kind.build().predict_targets(&b, 5.0, 2).unwrap();
            assert_eq!(out.len(), 2 * 2 * 2);
            assert!(out.iter().all(|v| v.is_finite()), "{kind}: {out:?}");
        }
        let mut bad = two_scenes();
        bad.history[14] = f32::NAN;
        let e = KalmanFilter::cv()
            .predict_targets(&bad, 5.0, 2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("scene 1") && e.contains("step 1"), "{e}");
        assert!(ConstantVelocity.predict_targets(&b, 0.0, 2).is_err());
        let mut bad = two_scenes();
        bad.scene_sizes = vec![2, 2];
        assert!(ConstantVelocity.predict_targets(&bad, 5.0, 2).is_err());
    }

    #[test]
    fn kinds() {
        for kind in BaselineKind::ALL {
            assert_eq!(kind.name().parse::<BaselineKind>().unwrap(), kind);
            assert_eq!(kind.build().name(), kind.name());
            assert_eq!(kind.to_string(), kind.name());
        }
        let e = "kf".parse::<BaselineKind>().unwrap_err().to_string();
        assert!(e.contains("cv, kf-cv, kf-ca"), "{e}");
        let mut p = KalmanParams::default_for(MotionModel::ConstantVelocity);
        p.measurement_std_m = -1.0;
        assert!(KalmanFilter::new(MotionModel::ConstantVelocity, p).is_err());
        p.measurement_std_m = f64::NAN;
        assert!(KalmanFilter::new(MotionModel::ConstantVelocity, p).is_err());
    }

    fn random_track() -> impl Strategy<Value = (Vec<f32>, Vec<u8>, f64, usize)> {
        (
            1usize..25,
            0usize..31,
            prop::sample::select(vec![5.0, 10.0]),
        )
            .prop_flat_map(|(l, t, rate)| {
                (
                    prop::collection::vec(-500.0f32..500.0, 2 * l),
                    prop::collection::vec(0u8..2, l),
                    Just(rate),
                    Just(t),
                )
            })
    }

    proptest! {
        #[test]
        fn outputs_are_finite((hist, obs, rate, t) in random_track()) {
            for kind in BaselineKind::ALL {
                let out = predict(kind.build().as_ref(), &hist, &obs, rate, t);
                prop_assert!(out.iter().all(|v| v.is_finite()), "{}: {:?}", kind, out);
            }
        }

        #[test]
        fn cv_is_exact_for_any_mask(
            v in (-40.0f64..40.0, -40.0f64..40.0),
            obs in prop::collection::vec(0u8..2, 2..25),
        ) {
            prop_assume!(obs.iter().filter(|&&o| o == 1).count() >= 2);
            let (hist, fut) = track(obs.len(), 25, 5.0, |s| [v.0 * s, v.1 * s]);
            let out = predict(&ConstantVelocity, &hist, &obs, 5.0, 25);
            prop_assert!(max_error(&out, &fut) < 1e-3, "{:?}", out);
        }
    }
}
