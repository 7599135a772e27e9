//! SVG plots of predictions, for people who would rather look than read
//! (`mtft predict --plot`, `mtft plot`).
//!
//! One panel per scene, in a grid: the target's observed history (grey dots joined by a
//! line; the count of missing steps in the panel's title), its real future where known
//! (green, dashed), each model's prediction (one colour per model, the same as in the
//! MCAP view), and the neighbours' histories (faint) when the predictions carry them.
//! Axes are the log's, in the unit of [`Predictions::unit`], with equal scales (a
//! straight road looks straight) and a scale bar; the panel fits the target, not the
//! neighbours. Plain SVG 1.1 written by hand, numbers to 0.01 px: the same predictions
//! give the same bytes.

use std::fmt::Write as _;

use crate::error::{Error, Result};
use crate::output::{Predictions, ScenePrediction, MODEL_COLORS};

/// What to draw.
#[derive(Clone, Debug, PartialEq)]
pub struct PlotOptions {
    /// Only scenes of these target ids (all when empty).
    pub targets: Vec<String>,
    /// At most this many panels (the first scenes that match).
    pub max_panels: usize,
    /// Panels per row.
    pub columns: usize,
    /// Panel width and height, px.
    pub panel: (f64, f64),
}

impl Default for PlotOptions {
    fn default() -> Self {
        PlotOptions {
            targets: Vec::new(),
            max_panels: 12,
            columns: 3,
            panel: (380.0, 300.0),
        }
    }
}

/// Text for XML 1.0 content and attributes. Control characters are not allowed there,
/// not even as character references, nor are U+FFFE and U+FFFF: each is drawn as U+FFFD.
fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            c if c.is_control() || c == '\u{fffe}' || c == '\u{ffff}' => out.push('\u{fffd}'),
            c => out.push(c),
        }
    }
    out
}

fn rgb(m: usize) -> String {
    let (r, g, b) = MODEL_COLORS[m % MODEL_COLORS.len()];
    format!(
        "rgb({},{},{})",
        (r * 255.0).round(),
        (g * 255.0).round(),
        (b * 255.0).round()
    )
}

/// `text`, cut to `n` characters with an ellipsis.
fn clip_text(text: &str, n: usize) -> String {
    if text.chars().count() <= n {
        text.to_string()
    } else {
        let mut t: String = text.chars().take(n.saturating_sub(1)).collect();
        t.push('…');
        t
    }
}

/// A round length near `span / 4` for the scale bar: 1, 2 or 5 times a power of ten.
fn nice(span: f64) -> f64 {
    let raw = (span / 4.0).max(1e-9);
    let p = 10f64.powf(raw.log10().floor());
    [5.0, 2.0, 1.0]
        .into_iter()
        .map(|m| m * p)
        .find(|&v| v <= raw)
        .unwrap_or(p)
}

/// Renders the chosen scenes as one SVG document.
pub fn svg(p: &Predictions, opts: &PlotOptions) -> Result<String> {
    let chosen: Vec<&ScenePrediction> = p
        .scenes
        .iter()
        .filter(|s| opts.targets.is_empty() || opts.targets.iter().any(|t| t == &s.target_id))
        .take(opts.max_panels.max(1))
        .collect();
    if chosen.is_empty() {
        let mut ids: Vec<&str> = p.scenes.iter().map(|s| s.target_id.as_str()).collect();
        ids.sort_unstable();
        ids.dedup();
        let shown: Vec<&str> = ids.iter().take(20).copied().collect();
        return Err(Error::Input(if p.scenes.is_empty() {
            "nothing to plot: there are no predictions".to_string()
        } else {
            format!(
                "no prediction for target {}; the targets are {}{}",
                opts.targets.join(", "),
                shown.join(", "),
                if ids.len() > shown.len() { ", ..." } else { "" }
            )
        }));
    }
    let k = 1.0 / p.unit.metres();
    let unit = p.unit.name();
    let cols = opts.columns.clamp(1, chosen.len());
    let rows = chosen.len().div_ceil(cols);
    let (pw, ph) = opts.panel;
    let legend_h = 28.0;
    let (w, h) = (pw * cols as f64, legend_h + ph * rows as f64);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif" font-size="11">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    // Legend.
    let mut x = 10.0;
    let mut item = |s: &mut String, label: &str, stroke: &str, dash: &str| {
        let _ = writeln!(
            s,
            r#"<line x1="{x:.2}" y1="14" x2="{:.2}" y2="14" stroke="{stroke}" stroke-width="2.5"{dash}/><text x="{:.2}" y="18">{}</text>"#,
            x + 22.0,
            x + 26.0,
            esc(label)
        );
        x += 36.0 + 6.5 * label.len() as f64;
    };
    item(&mut s, "history", "rgb(110,110,110)", "");
    item(
        &mut s,
        "truth",
        "rgb(40,170,70)",
        r#" stroke-dasharray="5,3""#,
    );
    for (m, name) in p.models.iter().enumerate() {
        item(&mut s, name, &rgb(m), "");
    }
    item(&mut s, "neighbours", "rgb(200,200,200)", "");

    for (n, sc) in chosen.iter().enumerate() {
        let (ox, oy) = ((n % cols) as f64 * pw, legend_h + (n / cols) as f64 * ph);
        let pts = |v: &[[f64; 2]]| v.iter().map(|p| [p[0] * k, p[1] * k]).collect::<Vec<_>>();
        let history: Vec<[f64; 2]> = pts(&sc.history.iter().flatten().copied().collect::<Vec<_>>());
        let truth: Vec<[f64; 2]> = sc
            .truth
            .as_deref()
            .map(|t| pts(&t.iter().flatten().copied().collect::<Vec<_>>()))
            .unwrap_or_default();
        let preds: Vec<Vec<[f64; 2]>> = sc.predicted.iter().map(|v| pts(v)).collect();
        let all: Vec<[f64; 2]> = history
            .iter()
            .chain(&truth)
            .chain(preds.iter().flatten())
            .copied()
            .collect();
        let (mut x0, mut x1, mut y0, mut y1): (f64, f64, f64, f64) = all.iter().fold(
            (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ),
            |(a, b, c, d), p| (a.min(p[0]), b.max(p[0]), c.min(p[1]), d.max(p[1])),
        );
        if !x0.is_finite() {
            (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
        }
        // Plot area inside the panel, equal scales, at least 10 m across.
        let (ax, ay, aw, ah) = (ox + 10.0, oy + 34.0, pw - 20.0, ph - 44.0);
        let min_span = 10.0 * k;
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let span_x = ((x1 - x0) * 1.15).max(min_span);
        let span_y = ((y1 - y0) * 1.15).max(min_span);
        let scale = (aw / span_x).min(ah / span_y);
        let tx = |x: f64| ax + aw / 2.0 + (x - cx) * scale;
        let ty = |y: f64| ay + ah / 2.0 - (y - cy) * scale;
        let path = |v: &[[f64; 2]]| {
            v.iter()
                .map(|p| format!("{:.2},{:.2}", tx(p[0]), ty(p[1])))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let missing = sc.history.iter().filter(|h| h.is_none()).count();
        let _ = writeln!(s, r#"<g>"#);
        let _ = writeln!(
            s,
            r#"<rect x="{:.2}" y="{:.2}" width="{:.2}" height="{:.2}" fill="none" stroke="rgb(200,200,200)"/>"#,
            ox + 4.0,
            oy + 4.0,
            pw - 8.0,
            ph - 8.0
        );
        let chars = ((pw - 20.0) / 6.3) as usize;
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" font-weight="bold">{}</text>"#,
            ox + 10.0,
            oy + 18.0,
            esc(&clip_text(&format!("target {}", sc.target_id), chars))
        );
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" fill="rgb(90,90,90)">{}</text>"#,
            ox + 10.0,
            oy + 30.0,
            esc(&clip_text(
                &format!(
                    "t = {:.2} s, {} of {} history steps missing, recording {}",
                    sc.prediction_time,
                    missing,
                    sc.history.len(),
                    sc.recording
                ),
                chars
            ))
        );
        let clip = format!("clip{n}");
        let _ = writeln!(
            s,
            r#"<clipPath id="{clip}"><rect x="{ax:.2}" y="{ay:.2}" width="{aw:.2}" height="{ah:.2}"/></clipPath><g clip-path="url(#{clip})">"#
        );
        for nb in &sc.neighbours {
            let v: Vec<[f64; 2]> = pts(&nb.history.iter().flatten().copied().collect::<Vec<_>>());
            if v.len() >= 2 {
                let _ = writeln!(
                    s,
                    r#"<polyline points="{}" fill="none" stroke="rgb(200,200,200)" stroke-width="2"/>"#,
                    path(&v)
                );
            }
            if let Some(last) = v.last() {
                let _ = writeln!(
                    s,
                    r#"<circle cx="{:.2}" cy="{:.2}" r="2.5" fill="rgb(200,200,200)"/>"#,
                    tx(last[0]),
                    ty(last[1])
                );
            }
        }
        let start: Option<[f64; 2]> = history.last().copied();
        if history.len() >= 2 {
            let _ = writeln!(
                s,
                r#"<polyline points="{}" fill="none" stroke="rgb(110,110,110)" stroke-width="1.5"/>"#,
                path(&history)
            );
        }
        for p in &history {
            let _ = writeln!(
                s,
                r#"<circle cx="{:.2}" cy="{:.2}" r="2.2" fill="rgb(110,110,110)"/>"#,
                tx(p[0]),
                ty(p[1])
            );
        }
        for (m, v) in preds.iter().enumerate() {
            let v: Vec<[f64; 2]> = start.into_iter().chain(v.iter().copied()).collect();
            let _ = writeln!(
                s,
                r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="2"/>"#,
                path(&v),
                rgb(m)
            );
        }
        if !truth.is_empty() {
            let v: Vec<[f64; 2]> = start.into_iter().chain(truth.iter().copied()).collect();
            let _ = writeln!(
                s,
                r#"<polyline points="{}" fill="none" stroke="rgb(40,170,70)" stroke-width="2" stroke-dasharray="5,3"/>"#,
                path(&v)
            );
        }
        let _ = writeln!(s, "</g>");
        // Scale bar.
        let bar = nice(aw / scale);
        let (bx, by) = (ax + 4.0, ay + ah - 6.0);
        let label = if bar.fract() == 0.0 {
            format!("{} {unit}", bar as i64)
        } else {
            format!("{bar} {unit}")
        };
        let _ = writeln!(
            s,
            r#"<line x1="{bx:.2}" y1="{by:.2}" x2="{:.2}" y2="{by:.2}" stroke="black" stroke-width="2"/><text x="{:.2}" y="{:.2}">{}</text>"#,
            bx + bar * scale,
            bx,
            by - 4.0,
            esc(&label)
        );
        let _ = writeln!(s, "</g>");
    }
    s.push_str("</svg>\n");
    Ok(s)
}

/// A bar chart of counts per bin (the paper's Fig. 4: selected targets per missing
/// share), one bar per `labels[i]`, with each bar's count and share above it.
pub fn histogram_svg(title: &str, labels: &[String], counts: &[u64]) -> String {
    let (w, h) = (640.0, 360.0);
    let (left, right, top, bottom) = (56.0, 16.0, 40.0, 56.0);
    let total: u64 = counts.iter().sum();
    let max = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
    let n = counts.len().max(1) as f64;
    let slot = (w - left - right) / n;
    let plot_h = h - top - bottom;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif" font-size="11">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{:.2}" y="22" text-anchor="middle" font-size="13">{}</text>"#,
        w / 2.0,
        esc(title)
    );
    let base = top + plot_h;
    let _ = writeln!(
        s,
        r#"<line x1="{left:.2}" y1="{base:.2}" x2="{:.2}" y2="{base:.2}" stroke="black"/><line x1="{left:.2}" y1="{top:.2}" x2="{left:.2}" y2="{base:.2}" stroke="black"/>"#,
        w - right
    );
    let _ = writeln!(
        s,
        r#"<text x="16" y="{:.2}" transform="rotate(-90 16 {:.2})" text-anchor="middle">scenes</text>"#,
        top + plot_h / 2.0,
        top + plot_h / 2.0
    );
    for (i, (&c, label)) in counts.iter().zip(labels).enumerate() {
        let bh = plot_h * c as f64 / max;
        let x = left + slot * i as f64;
        let _ = writeln!(
            s,
            r#"<rect x="{:.2}" y="{:.2}" width="{:.2}" height="{bh:.2}" fill="rgb(70,120,190)"/>"#,
            x + slot * 0.1,
            base - bh,
            slot * 0.8
        );
        let share = if total > 0 {
            100.0 * c as f64 / total as f64
        } else {
            0.0
        };
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" text-anchor="middle">{c} ({share:.1}%)</text>"#,
            x + slot / 2.0,
            base - bh - 4.0
        );
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" text-anchor="middle">{}</text>"#,
            x + slot / 2.0,
            base + 16.0,
            esc(label)
        );
    }
    let _ = writeln!(
        s,
        r#"<text x="{:.2}" y="{:.2}" text-anchor="middle">missing share of the history ({total} scenes)</text>"#,
        left + (w - left - right) / 2.0,
        h - 14.0
    );
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::Unit;

    fn preds() -> Predictions {
        Predictions {
            preset: "highd".into(),
            rate_hz: 5.0,
            history_len: 3,
            future_len: 2,
            unit: Unit::Metres,
            models: vec!["cv".into(), "a<b".into()],
            scenes: vec![ScenePrediction {
                recording: "r".into(),
                target_id: "7".into(),
                prediction_time: 1.0,
                history: vec![Some([0.0, 0.0]), None, Some([2.0, 0.0])],
                truth: Some(vec![Some([3.0, 0.0]), Some([4.0, 0.0])]),
                predicted: vec![vec![[3.0, 0.1], [4.0, 0.2]], vec![[3.0, 0.0], [4.0, 0.0]]],
                neighbours: Vec::new(),
            }],
        }
    }

    #[test]
    fn draws_each_model_and_escapes_text() {
        let s = svg(&preds(), &PlotOptions::default()).unwrap();
        assert!(s.starts_with("<svg") && s.ends_with("</svg>\n"));
        assert!(s.contains("a&lt;b") && !s.contains("a<b"));
        assert!(s.contains("1 of 3 history steps missing"));
        assert_eq!(
            s.matches("<polyline").count(),
            1 + 1 + 2,
            "truth, history, two models"
        );
        assert_eq!(s, svg(&preds(), &PlotOptions::default()).unwrap());
    }

    #[test]
    fn control_characters_are_replaced_in_the_xml() {
        assert_eq!(
            esc("a\x1b[2J\x00b\u{ffff}\t&"),
            "a\u{fffd}[2J\u{fffd}b\u{fffd}\u{fffd}&amp;"
        );
    }

    #[test]
    fn unknown_target_lists_the_known_ones() {
        let o = PlotOptions {
            targets: vec!["9".into()],
            ..PlotOptions::default()
        };
        let e = svg(&preds(), &o).unwrap_err().to_string();
        assert!(
            e.contains("no prediction for target 9") && e.contains("are 7"),
            "{e}"
        );
    }

    #[test]
    fn scale_bar_lengths_are_round() {
        assert_eq!(nice(40.0), 10.0);
        assert_eq!(nice(9.0), 2.0);
        assert_eq!(nice(300.0), 50.0);
    }

    #[test]
    fn histogram_bars_scale_with_counts() {
        let labels: Vec<String> = ["0-10%", "10-20%", "20-30%"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let svg = histogram_svg("Fig. 4", &labels, &[2, 6, 0]);
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>\n"));
        // The tallest bar spans the plot height (264 px); the first a third of it.
        assert!(svg.contains(r#"height="264.00""#), "{svg}");
        assert!(svg.contains(r#"height="88.00""#), "{svg}");
        assert!(
            svg.contains(">6 (75.0%)<") && svg.contains(">0 (0.0%)<") && svg.contains(">10-20%<")
        );
        assert!(svg.contains("(8 scenes)"));
    }
}
