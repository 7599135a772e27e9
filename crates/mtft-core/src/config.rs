//! Model configuration: the release's presets (`docs/model.md`) and the paper's ablation
//! variants.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use crate::error::{Error, Result};

/// A named dataset setting of the released model (the presets' table in `docs/model.md`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    Highd,
    Ngsim,
    Argoverse,
    Iargoverse,
}

impl Preset {
    pub const ALL: [Preset; 4] = [
        Preset::Highd,
        Preset::Ngsim,
        Preset::Argoverse,
        Preset::Iargoverse,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Highd => "highd",
            Preset::Ngsim => "ngsim",
            Preset::Argoverse => "argoverse",
            Preset::Iargoverse => "iargoverse",
        }
    }

    /// Sampling rate of the model's history and future, in Hz.
    pub fn rate_hz(self) -> f64 {
        match self {
            Preset::Highd | Preset::Ngsim => 5.0,
            Preset::Argoverse | Preset::Iargoverse => 10.0,
        }
    }

    /// Highway presets train with MSE; urban ones with the L1 loss and random rotation.
    pub fn is_highway(self) -> bool {
        matches!(self, Preset::Highd | Preset::Ngsim)
    }

    /// Whether a model of one preset may run on scenes of the other: same rate, same
    /// kind of road.
    pub fn compatible(self, other: Preset) -> bool {
        self.rate_hz() == other.rate_hz() && self.is_highway() == other.is_highway()
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Preset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                Error::Config(format!(
                    "unknown preset `{s}` (expected one of highd, ngsim, argoverse, iargoverse)"
                ))
            })
    }
}

/// The model and its ablations (paper, Ablation Experiments).
///
/// * `Mtft`: scale masks (MAH) and CRMF, the released model.
/// * `MTf`: scale masks, no CRMF. The temporal feature is built from the last encoder
///   pass: its heads are merged per step with `enc_l2` (the same layer that merges
///   passes 1-3), giving `[N, L, D]`, and the L rows are flattened into the MLP
///   `enc_l4(leaky_relu(enc_l3(.)))`, with `enc_l3: L*D -> L*D/2`. It has no
///   `MultiScaleFus.*` tensors.
/// * `VTf`: as `MTf`, but without scale masks: every head sees every observed step
///   (the observation mask still blocks missing keys).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Variant {
    #[serde(rename = "mtft")]
    Mtft,
    #[serde(rename = "m-tf")]
    MTf,
    #[serde(rename = "v-tf")]
    VTf,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::Mtft => "mtft",
            Variant::MTf => "m-tf",
            Variant::VTf => "v-tf",
        }
    }

    pub fn has_crmf(self) -> bool {
        self == Variant::Mtft
    }

    pub fn has_scale_masks(self) -> bool {
        self != Variant::VTf
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Variant {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "mtft" => Ok(Variant::Mtft),
            "m-tf" | "mtf" => Ok(Variant::MTf),
            "v-tf" | "vtf" => Ok(Variant::VTf),
            _ => Err(Error::Config(format!(
                "unknown variant `{s}` (expected mtft, m-tf or v-tf)"
            ))),
        }
    }
}

/// The longest history or future, in steps, of a model or a scene (1000 s at 10 Hz):
/// a length from a file or an argument is checked against it before it is allocated.
pub const MAX_LEN: usize = 10_000;

/// Bounds of a model's sizes (the released model: D = 128, H = 5).
pub const MAX_HIDDEN: usize = 8192;
pub const MAX_HEADS: usize = 256;
/// The most parameters a model may have (4 GB of f32); the released one has 4.4 million.
pub const MAX_PARAMETERS: usize = 1 << 30;

/// Everything that fixes the model's shapes and behaviour.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub preset: Preset,
    pub variant: Variant,
    /// History steps.
    pub history_len: usize,
    /// Future steps.
    pub future_len: usize,
    /// Hidden size D.
    pub hidden: usize,
    /// Number of scales (= heads) H.
    pub heads: usize,
    /// Dropout probability of the decoder MLP (training only).
    pub dropout: f64,
    /// Rotate each scene to its target's heading before the forward pass and the
    /// prediction back after it ([`crate::model::heading`]). Ours, not the release's: false
    /// for the authors' checkpoints, true for the models this project trains.
    #[serde(default)]
    pub align_heading: bool,
    /// The network predicts the residual to this baseline's path of the target (its own
    /// history only, in the frame the network sees), added to the decoder's output.
    /// Ours, not the release's: a model trained on a CPU budget starts from physics
    /// instead of from nothing. None for the authors' checkpoints.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior: Option<BaselineKind>,
    /// The target's own history (positions, mask) and the prior's path reach the
    /// decoder directly: a linear layer on them, standardised by fixed statistics of the
    /// training data, is added to `v_tar` ([`crate::model::skip`]). Ours, not the
    /// release's: a small network learns from exactly these inputs in a few thousand
    /// steps what the full encoder has not yet learnt on a CPU budget.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub history_skip: bool,
    /// Move each scene so that its target's last observed position is the origin before
    /// the forward pass, and the prediction back after it ([`crate::Mtft::predict`]). Ours,
    /// not the release's: a model trained with the origin at the last observed position
    /// then forecasts the same whatever frame a caller's scene is in (a hidden target's
    /// true current position, a log's axes), as a real tracker would see it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub recentre: bool,
    /// Each forecast is the mean of the network on the scene and on its mirror image
    /// (`y -> -y` in the frame the network sees, after heading alignment), the second
    /// mirrored back. Ours, not the release's: without a map nothing says which side of
    /// a road is which, so the two are equally good forecasts whose mean errs less; it
    /// costs a second forward pass. `single_pass` on a loaded model turns it off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub mirror_average: bool,
    /// A target that moved slower than [`crate::model::frame::STILL_SPEED`] over its
    /// observed history (parked, queued) is forecast by this baseline instead of the
    /// network. Ours, not the release's: a model trained on Argoverse's AGENT tracks,
    /// which drive through the scene, has seen almost no such target (0.5 % of them),
    /// and its learnt residual sends a parked car off as if it drove.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub still_baseline: Option<BaselineKind>,
}

impl Config {
    /// The released setting of a preset (D = 128, H = 5), variant MTFT.
    pub fn preset(preset: Preset) -> Self {
        let (history_len, future_len, dropout) = match preset {
            Preset::Highd => (15, 25, 0.15),
            Preset::Ngsim => (15, 25, 0.25),
            Preset::Argoverse => (20, 30, 0.10),
            Preset::Iargoverse => (20, 30, 0.25),
        };
        Config {
            preset,
            variant: Variant::Mtft,
            history_len,
            future_len,
            hidden: 128,
            heads: 5,
            dropout,
            align_heading: false,
            prior: None,
            history_skip: false,
            recentre: false,
            mirror_average: false,
            still_baseline: None,
        }
    }

    pub fn with_variant(mut self, variant: Variant) -> Self {
        self.variant = variant;
        self
    }

    pub fn with_align_heading(mut self, align: bool) -> Self {
        self.align_heading = align;
        self
    }

    pub fn with_prior(mut self, prior: Option<BaselineKind>) -> Self {
        self.prior = prior;
        self
    }

    pub fn with_history_skip(mut self, skip: bool) -> Self {
        self.history_skip = skip;
        self
    }

    pub fn with_recentre(mut self, recentre: bool) -> Self {
        self.recentre = recentre;
        self
    }

    pub fn with_mirror_average(mut self, mirror: bool) -> Self {
        self.mirror_average = mirror;
        self
    }

    pub fn with_still_baseline(mut self, baseline: Option<BaselineKind>) -> Self {
        self.still_baseline = baseline;
        self
    }

    /// Inputs of the history skip: the target's L positions (x, y) and L mask values,
    /// then the prior's T positions when the config has a prior.
    pub fn skip_inputs(&self) -> usize {
        3 * self.history_len
            + if self.prior.is_some() {
                2 * self.future_len
            } else {
                0
            }
    }

    /// A reduced hidden size, for small test fixtures (the released model uses 128).
    pub fn with_hidden(mut self, hidden: usize) -> Self {
        self.hidden = hidden;
        self
    }

    pub fn validate(&self) -> Result<()> {
        let Config {
            history_len: l,
            future_len: t,
            hidden: d,
            heads: h,
            dropout,
            ..
        } = *self;
        if l == 0 || t == 0 || h == 0 {
            return Err(Error::Config(format!(
                "history_len ({l}), future_len ({t}) and heads ({h}) must be positive"
            )));
        }
        if d == 0 || d % 4 != 0 {
            return Err(Error::Config(format!(
                "hidden size {d} must be a positive multiple of 4 (the decoder uses D/2 and D/4)"
            )));
        }
        for (name, v, max) in [
            ("history_len", l, MAX_LEN),
            ("future_len", t, MAX_LEN),
            ("hidden", d, MAX_HIDDEN),
            ("heads", h, MAX_HEADS),
        ] {
            if v > max {
                return Err(Error::Config(format!(
                    "{name} {v} is more than the limit of {max}"
                )));
            }
        }
        // Within those bounds the shapes cannot overflow; their total is bounded too.
        if self.parameter_count() > MAX_PARAMETERS {
            return Err(Error::Config(format!(
                "{} parameters (history_len {l}, hidden {d}, heads {h}) are more than the limit of {MAX_PARAMETERS}",
                self.parameter_count()
            )));
        }
        if !(0.0..1.0).contains(&dropout) {
            return Err(Error::Config(format!(
                "dropout {dropout} must be in [0, 1)"
            )));
        }
        Ok(())
    }

    /// Rows flattened into `enc_l3`: L steps of F and H rows of R_c for MTFT, the L
    /// merged steps for the ablations.
    pub fn temporal_rows(&self) -> usize {
        if self.variant.has_crmf() {
            self.history_len + self.heads
        } else {
            self.history_len
        }
    }

    /// Every tensor of the model with its shape, in checkpoint key order. `enc_l5` is
    /// listed: released checkpoints carry it, and we write it so that files we train
    /// load into the authors' code too.
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (d, h) = (self.hidden, self.heads);
        let flat = self.temporal_rows() * d;
        let mut out: Vec<(String, Vec<usize>)> = Vec::new();
        let mut push = |name: &str, weight: Vec<usize>, bias: usize| {
            out.push((format!("{name}.weight"), weight));
            out.push((format!("{name}.bias"), vec![bias]));
        };
        let mha = |push: &mut dyn FnMut(&str, Vec<usize>, usize), prefix: &str| {
            for proj in ["W_Q", "W_K", "W_V"] {
                push(&format!("{prefix}.{proj}"), vec![h * d, d], h * d);
            }
            push(&format!("{prefix}.layer_norm"), vec![d], d);
        };
        push("enc_l1", vec![d, 2], d);
        mha(&mut push, "TempEL.enc_self_attn");
        push("TempEL.ffn.Linear1", vec![2 * d, d], 2 * d);
        push("TempEL.ffn.Linear2", vec![d, 2 * d], d);
        push("TempEL.ffn.layer_norm", vec![d], d);
        push("enc_l2", vec![d, h * d], d);
        if self.variant.has_crmf() {
            for proj in ["W_Q", "W_K", "W_V"] {
                push(&format!("MultiScaleFus.{proj}"), vec![d, d], d);
            }
        }
        push("enc_l3", vec![flat / 2, flat], flat / 2);
        push("enc_l4", vec![d, flat / 2], d);
        mha(&mut push, "GlobalSocial");
        push("enc_l5", vec![d, h * d], d);
        push("dec_l1", vec![d / 2, d], d / 2);
        push("dec_l2", vec![d / 4, d / 2], d / 4);
        push("dec_l3", vec![2, d / 4], 2);
        // The decoder's LSTM cell (torch.nn.LSTMCell names), before dec_l1.
        let at = out.len() - 6;
        out.splice(
            at..at,
            [
                ("dec_LT.weight_ih".to_string(), vec![4 * d, d]),
                ("dec_LT.weight_hh".to_string(), vec![4 * d, d]),
                ("dec_LT.bias_ih".to_string(), vec![4 * d]),
                ("dec_LT.bias_hh".to_string(), vec![4 * d]),
            ],
        );
        if self.history_skip {
            let f = self.skip_inputs();
            out.extend([
                ("dec_skip.weight".to_string(), vec![d, f]),
                ("dec_skip.bias".to_string(), vec![d]),
                ("dec_skip.input_mean".to_string(), vec![f]),
                ("dec_skip.input_std".to_string(), vec![f]),
            ]);
        }
        out
    }

    pub fn parameter_count(&self) -> usize {
        self.tensor_shapes()
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

    /// Floating-point operations (a multiply and an add count two) of one vehicle's
    /// encoding, forward, from the embedding to `e_temp`: the part whose cost grows with
    /// the vehicles of a scene, and almost all of a forecast's. Products only: masks,
    /// softmax, layer norms and activations add about one per element and are left out.
    pub fn encoding_flops(&self) -> u64 {
        let (l, d, h) = (
            self.history_len as u64,
            self.hidden as u64,
            self.heads as u64,
        );
        let linear = |rows: u64, inputs: u64, outputs: u64| 2 * rows * inputs * outputs;
        let embedding = linear(l, 2, d);
        // One pass of the shared encoder layer: Q, K, V to H heads, scores and context
        // per head, the feed-forward on each head's rows.
        let pass = 3 * linear(l, d, h * d)
            + 2 * h * linear(l, d, l)
            + h * (linear(l, d, 2 * d) + linear(l, 2 * d, d));
        // enc_l2 merges the heads after passes 1-3, and after pass 4 for the ablations.
        let merges = if self.variant.has_crmf() { 3 } else { 4 };
        let merge = linear(l, h * d, d);
        let fusion = if self.variant.has_crmf() {
            // W_Q on R_c, W_K and W_V on R_m, then a score and a weighted sum per step and scale.
            linear(h, d, d) + 2 * linear(h * l, d, d) + 2 * linear(l * h, d, 1)
        } else {
            0
        };
        let flat = self.temporal_rows() as u64 * d;
        let mlp = linear(1, flat, flat / 2) + linear(1, flat / 2, d);
        embedding + 4 * pass + merges * merge + fusion + mlp
    }
}

/// The physics baselines by name: `mtft eval --model`, and a model's prior
/// ([`Config::prior`]). They are implemented in [`crate::baselines`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum BaselineKind {
    /// `cv`: [`crate::baselines::ConstantVelocity`].
    #[serde(rename = "cv")]
    Cv,
    /// `kf-cv`: [`crate::baselines::KalmanFilter::cv`].
    #[serde(rename = "kf-cv")]
    KfCv,
    /// `kf-ca`: [`crate::baselines::KalmanFilter::ca`].
    #[serde(rename = "kf-ca")]
    KfCa,
}

impl BaselineKind {
    pub const ALL: [BaselineKind; 3] = [BaselineKind::Cv, BaselineKind::KfCv, BaselineKind::KfCa];

    pub fn name(self) -> &'static str {
        match self {
            BaselineKind::Cv => "cv",
            BaselineKind::KfCv => "kf-cv",
            BaselineKind::KfCa => "kf-ca",
        }
    }
}

impl fmt::Display for BaselineKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for BaselineKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        BaselineKind::ALL
            .into_iter()
            .find(|k| k.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                Error::Config(format!(
                    "unknown baseline `{s}` (expected one of cv, kf-cv, kf-ca)"
                ))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_model_has_48_tensors_and_4_360_610_parameters_at_l15() {
        let c = Config::preset(Preset::Highd);
        assert_eq!(c.tensor_shapes().len(), 48);
        assert_eq!(c.parameter_count(), 4_360_610);
    }

    #[test]
    fn a_vehicle_encoding_costs_what_its_products_add_up_to() {
        // D = 32, H = 5, L = 20, counted by hand as multiply-adds:
        // embedding 20*2*32 = 1,280; a pass 3*20*32*160 + 2*5*20*20*32 + 5*(20*32*64*2)
        // = 307,200 + 128,000 + 409,600 = 844,800, four of them 3,379,200; enc_l2 three
        // times 3*20*160*32 = 307,200; fusion 5*32*32 + 2*100*32*32 + 2*100*32 = 216,320;
        // enc_l3 800*400 = 320,000 and enc_l4 400*32 = 12,800. Sum 4,236,800.
        let c = Config::preset(Preset::Argoverse).with_hidden(32);
        assert_eq!(c.encoding_flops(), 2 * 4_236_800);
        // M-TF: enc_l2 a fourth time, no fusion, enc_l3 on the L merged rows (640 -> 320).
        let m = c.clone().with_variant(Variant::MTf);
        let expected = 4_236_800 + 102_400 - 216_320 - 320_000 + 640 * 320 - 12_800 + 320 * 32;
        assert_eq!(m.encoding_flops(), 2 * expected);
    }

    #[test]
    fn ablations_drop_the_fusion_tensors_and_shrink_enc_l3() {
        let c = Config::preset(Preset::Argoverse).with_variant(Variant::MTf);
        let shapes = c.tensor_shapes();
        assert_eq!(shapes.len(), 42);
        assert!(!shapes.iter().any(|(n, _)| n.starts_with("MultiScaleFus")));
        let enc_l3 = shapes.iter().find(|(n, _)| n == "enc_l3.weight").unwrap();
        assert_eq!(enc_l3.1, vec![20 * 128 / 2, 20 * 128]);
    }

    #[test]
    fn presets_parse_and_validate() {
        for p in Preset::ALL {
            assert_eq!(p.name().parse::<Preset>().unwrap(), p);
            Config::preset(p).validate().unwrap();
        }
        assert!("highway".parse::<Preset>().is_err());
        assert!(Config::preset(Preset::Highd)
            .with_hidden(6)
            .validate()
            .is_err());
    }
}
