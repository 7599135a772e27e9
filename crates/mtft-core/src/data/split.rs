//! Seeded train/val/test splits that never put one vehicle (or sequence) in two splits.
//!
//! * By vehicle (highway and generic logs): within each recording, the sorted list of all
//!   its track ids is shuffled with `SplitMix64::named(seed, "split/vehicle/" + recording)`
//!   and cut at the fractions; a scene goes to the split of its target. Neighbour rows
//!   are context and may be vehicles of another split (as in the CS-LSTM preprocessing);
//!   what is never shared is a target.
//! * By sequence (Argoverse): the input files, in their discovery order, are shuffled
//!   with `SplitMix64::named(seed, "split/sequence")` and cut at the fractions; all scenes
//!   of a file go to its split.
//!
//! Cut points: `n_train = round(n * f_train)`, `n_val = round(n * f_val)` (capped so the
//! sum does not exceed n), the rest is test. The same ids and seed give the same split on
//! every machine (SplitMix64 is fixed forever).

use std::fmt;
use std::str::FromStr;

use crate::rng::SplitMix64;

pub const NAMES: [&str; 3] = ["train", "val", "test"];

/// Fractions of train, val and test, summing to 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fractions(pub [f64; 3]);

impl Default for Fractions {
    fn default() -> Self {
        Fractions([0.7, 0.1, 0.2])
    }
}

impl FromStr for Fractions {
    type Err = String;
    /// `70/10/20` (percent or any weights, normalised) or `0.7,0.1,0.2`.
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(['/', ',', ':']).map(str::trim).collect();
        if parts.len() != 3 {
            return Err(format!("split `{s}`: expected three numbers like 70/10/20"));
        }
        let mut v = [0.0; 3];
        for (i, p) in parts.iter().enumerate() {
            v[i] = p
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x >= 0.0)
                .ok_or_else(|| format!("split `{s}`: `{p}` is not a non-negative number"))?;
        }
        let sum: f64 = v.iter().sum();
        if sum <= 0.0 {
            return Err(format!("split `{s}`: the parts sum to 0"));
        }
        Ok(Fractions(v.map(|x| x / sum)))
    }
}

impl fmt::Display for Fractions {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let [a, b, c] = self.0.map(|x| x * 100.0);
        write!(f, "{a}/{b}/{c}")
    }
}

/// What is kept apart between splits.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SplitBy {
    /// Sequence for Argoverse inputs, vehicle otherwise.
    #[default]
    Auto,
    Vehicle,
    Sequence,
}

impl FromStr for SplitBy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(SplitBy::Auto),
            "vehicle" | "track" => Ok(SplitBy::Vehicle),
            "sequence" | "file" => Ok(SplitBy::Sequence),
            _ => Err(format!(
                "unknown split key `{s}` (expected auto, vehicle or sequence)"
            )),
        }
    }
}

/// Split index (0 train, 1 val, 2 test) of each item, in the items' order.
pub fn assign(n: usize, fractions: Fractions, seed: u64, stream: &str) -> Vec<u8> {
    let mut order: Vec<usize> = (0..n).collect();
    SplitMix64::named(seed, stream).shuffle(&mut order);
    let n_train = ((n as f64 * fractions.0[0]).round() as usize).min(n);
    let n_val = ((n as f64 * fractions.0[1]).round() as usize).min(n - n_train);
    let mut out = vec![2u8; n];
    for (rank, &item) in order.iter().enumerate() {
        out[item] = if rank < n_train {
            0
        } else if rank < n_train + n_val {
            1
        } else {
            2
        };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_counts_and_stable() {
        let a = assign(100, Fractions::default(), 7, "s");
        let count = |k| a.iter().filter(|&&s| s == k).count();
        assert_eq!((count(0), count(1), count(2)), (70, 10, 20));
        assert_eq!(a, assign(100, Fractions::default(), 7, "s"));
        assert_ne!(a, assign(100, Fractions::default(), 8, "s"));
        assert_eq!(
            "70/10/20".parse::<Fractions>().unwrap(),
            Fractions::default()
        );
        assert!("70/30".parse::<Fractions>().is_err());
    }
}
