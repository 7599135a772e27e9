//! `mtft info`: what a weight file or batch file holds.

use std::collections::BTreeMap;
use std::path::PathBuf;

use std::io::Write;

use anyhow::Result;
use mtft_core::{weights, Batch, Config};

use super::ModelArgs;

/// Describe a weight file (its config and tensors) or, with --batch, a batch file.
#[derive(Debug, clap::Args)]
#[command(
    after_help = super::inputs::EXIT_CODES,
    group = clap::ArgGroup::new("what").required(true).args(["weights", "batch"]),
    override_usage = "mtft info --weights <FILE> [--preset <PRESET>] [--variant <VARIANT>]\n       mtft info --batch <FILE>"
)]
pub struct Args {
    // No default weights here: the group above makes --weights or --batch required.
    #[command(flatten)]
    pub weights: ModelArgs,
    /// A batch file instead of weights.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["weights", "preset", "variant"])]
    pub batch: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    // writeln! rather than println!: a closed pipe (`mtft info ... | head`) is an error
    // main treats as a clean exit, where println! would panic.
    let mut out = std::io::stdout().lock();
    if let Some(path) = args.batch {
        let b = Batch::read(&path)?;
        writeln!(
            out,
            "{}: {} scenes, {} vehicles, L = {}, T = {}",
            path.display(),
            b.num_scenes(),
            b.num_rows(),
            b.history_len,
            b.future_len
        )?;
        let observed = b.observed.iter().filter(|&&o| o == 1).count();
        writeln!(
            out,
            "observed history steps: {observed} of {}",
            b.observed.len()
        )?;
        for (k, v) in &b.metadata {
            writeln!(out, "  {k} = {}", truncate(v))?;
        }
        return Ok(());
    }
    let w = &args.weights;
    let Some(path) = &w.weights else {
        anyhow::bail!("give --weights FILE or --batch FILE");
    };
    let networks = weights::load_networks(path, &w.options())?;
    let metadata = weights::metadata(path).unwrap_or_default();
    if networks.len() > 1 {
        writeln!(
            out,
            "{}: an ensemble of {} networks; a forecast is the step-by-step mean of theirs",
            path.display(),
            networks.len()
        )?;
    }
    for (k, (config, tensors)) in networks.iter().enumerate() {
        let prefix = weights::member_prefix(k);
        let name = if networks.len() > 1 {
            format!("network {}", k + 1)
        } else {
            path.display().to_string()
        };
        describe(&mut out, &name, config, tensors.len())?;
        if let Some(summary) = training_summary(&metadata, &prefix) {
            writeln!(out, "{summary}")?;
        }
        for (name, shape) in config.tensor_shapes() {
            if tensors.contains_key(&name) {
                writeln!(out, "  {prefix}{name} {shape:?}")?;
            }
        }
    }
    Ok(())
}

/// One network's config in words: its size and the options around it.
fn describe(out: &mut impl Write, name: &str, config: &Config, tensors: usize) -> Result<()> {
    writeln!(
        out,
        "{name}: {} model, preset {}, L = {}, T = {}, D = {}, H = {}",
        config.variant,
        config.preset,
        config.history_len,
        config.future_len,
        config.hidden,
        config.heads
    )?;
    writeln!(
        out,
        "{tensors} tensors, {} parameters, {:.1} MFLOP per vehicle encoding",
        config.parameter_count(),
        config.encoding_flops() as f64 / 1e6
    )?;
    if config.align_heading {
        writeln!(
            out,
            "inputs turned to each target's heading before the forward pass (align_heading)"
        )?;
    }
    if let Some(prior) = config.prior {
        writeln!(
            out,
            "predicts the residual to the {prior} baseline's path of the target (prior)"
        )?;
    }
    if config.history_skip {
        writeln!(
            out,
            "the target's own history reaches the decoder through dec_skip (history_skip)"
        )?;
    }
    if config.recentre {
        writeln!(
            out,
            "each scene re-centred on its target's last observed position before the forward pass (recentre)"
        )?;
    }
    if config.mirror_average {
        writeln!(
            out,
            "each forecast the mean over the scene and its mirror image, two passes (mirror_average)"
        )?;
    }
    if let Some(baseline) = config.still_baseline {
        writeln!(
            out,
            "a target slower than 0.5 m/s over its history is forecast by {baseline} (still_baseline)"
        )?;
    }
    Ok(())
}

fn truncate(s: &str) -> String {
    if s.chars().count() > 100 {
        format!("{}...", s.chars().take(100).collect::<String>())
    } else {
        s.to_string()
    }
}

/// How a model file written by `mtft train` was trained, from its metadata: the epochs and
/// the kept one, then the recipe of its last `mtft train` run.
/// `prefix`: the network's in an ensemble file ([`weights::member_prefix`]).
fn training_summary(meta: &BTreeMap<String, String>, prefix: &str) -> Option<String> {
    let key = |name: &str| format!("{prefix}{name}");
    let record: serde_json::Value =
        serde_json::from_str(meta.get(&key("mtft.training.record"))?).ok()?;
    let epochs = record.as_array()?;
    let best = epochs
        .iter()
        .filter_map(|e| {
            Some((
                e["epoch"].as_u64()?,
                e["val_loss"].as_f64()?,
                e["val_ade"].as_f64()?,
            ))
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    let mut summary = format!(
        "trained {} epochs (mtft train); kept epoch {}: validation loss {:.3}, ADE {:.3} m",
        epochs.len(),
        best.0,
        best.1,
        best.2
    );
    if let Some(recipe) = meta
        .get(&key("mtft.training.options"))
        .and_then(|o| serde_json::from_str(o).ok())
        .and_then(|o| recipe(&o))
    {
        summary.push_str("\nrecipe: ");
        summary.push_str(&recipe);
    }
    Some(summary)
}

/// The `mtft train` options that shaped a run, in words (`mtft.training.options`).
fn recipe(o: &serde_json::Value) -> Option<String> {
    let epoch_scenes = match o["epoch_scenes"].as_u64() {
        Some(n) => format!("{n} scenes an epoch"),
        None => "the whole training set an epoch".into(),
    };
    let mut parts = vec![
        format!("{} scenes a step", o["batch_size"].as_u64()?),
        format!(
            "lr {} halved every {} epochs",
            o["learning_rate"].as_f64()?,
            o["halve_every"].as_u64()?
        ),
        epoch_scenes,
        format!("loss {}", o["loss"].as_str()?),
        format!(
            "hiding {} {}-{} %",
            o["hide_pattern"].as_str()?,
            o["hide_lo"].as_f64()? * 100.0,
            o["hide_hi"].as_f64()? * 100.0
        ),
        format!("origin {}", o["origin"].as_str()?),
        format!("seed {}", o["seed"].as_u64()?),
    ];
    for (key, words) in [
        ("freeze_encoder", "encoder frozen"),
        ("fresh_decoder", "decoder drawn afresh"),
        ("mirror", "scenes mirrored at random"),
        ("lr_fan_in", "lr fan-in"),
        ("zero_init_output", "readout from zero"),
    ] {
        if o[key].as_bool() == Some(true) {
            parts.push(words.into());
        }
    }
    if let Some(x) = o["readout_lr_scale"].as_f64().filter(|&x| x != 1.0) {
        parts.push(format!("readout lr x{x}"));
    }
    Some(parts.join(", "))
}
