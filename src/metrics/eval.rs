//! Scoring rendered images against their ground truth: PSNR, SSIM, LPIPS-alex and LPIPS-vgg per image
//! and their means, as JSON and as a table (for `nvs eval`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use image::Rgb32FImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::image::{psnr, ssim};
use super::lpips::{Lpips, LpipsNet};

/// Where the LPIPS trunks come from.
#[derive(Clone, Debug, Default)]
pub struct LpipsOptions {
    /// Skip LPIPS entirely (reported as unavailable with that reason).
    pub disabled: bool,
    /// Trunk checkpoints; `None` looks in torchvision's checkpoint folder.
    pub alex_trunk: Option<PathBuf>,
    pub vgg_trunk: Option<PathBuf>,
}

/// The two LPIPS networks, each loaded or the reason it is unavailable.
#[derive(Debug)]
pub struct LpipsModels {
    pub alex: std::result::Result<Lpips, String>,
    pub vgg: std::result::Result<Lpips, String>,
}

impl LpipsModels {
    pub fn load(options: &LpipsOptions) -> LpipsModels {
        let load = |net: LpipsNet, path: &Option<PathBuf>| {
            if options.disabled {
                return Err("LPIPS was turned off".to_string());
            }
            Lpips::load(net, path.as_deref()).map_err(|e| format!("{e:#}"))
        };
        LpipsModels {
            alex: load(LpipsNet::Alex, &options.alex_trunk),
            vgg: load(LpipsNet::Vgg, &options.vgg_trunk),
        }
    }

    /// No LPIPS: both reported unavailable with `reason`.
    pub fn none(reason: &str) -> LpipsModels {
        LpipsModels {
            alex: Err(reason.to_string()),
            vgg: Err(reason.to_string()),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageScores {
    pub name: String,
    pub psnr: f64,
    pub ssim: f64,
    pub lpips_alex: Option<f64>,
    pub lpips_vgg: Option<f64>,
}

/// Means over the images (PSNR per image, then averaged, as 3DGS reports it) and the per-image scores.
/// `lpips_*` is `null` in JSON when unavailable, with the reason in `lpips_*_unavailable`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub psnr: f64,
    pub ssim: f64,
    pub lpips_alex: Option<f64>,
    pub lpips_vgg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lpips_alex_unavailable: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lpips_vgg_unavailable: Option<String>,
    pub views: usize,
    pub per_image: Vec<ImageScores>,
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

/// Scores `names.len()` pairs; `load_pair(i)` gives `(render, ground truth)` of pair `i`, RGB in [0, 1]
/// of the same size. Pairs load and score in parallel for PSNR/SSIM; LPIPS runs one pair at a time
/// (candle uses every core itself). Shows a progress bar and ends with a summary line on stderr.
pub fn evaluate_pairs<F>(names: &[String], load_pair: F, lpips: &LpipsModels) -> Result<EvalReport>
where
    F: Fn(usize) -> Result<(Rgb32FImage, Rgb32FImage)> + Sync,
{
    anyhow::ensure!(!names.is_empty(), "no images to evaluate");
    let bar = crate::io::progress::bar(
        names.len() as u64,
        "eval {bar:30} {pos}/{len} {msg} [{elapsed}<{eta}]",
    );
    let score = |i: usize| -> Result<ImageScores> {
        let (render, gt) = load_pair(i).with_context(|| format!("loading pair `{}`", names[i]))?;
        anyhow::ensure!(
            render.dimensions() == gt.dimensions(),
            "`{}`: the render is {}x{} but the ground truth is {}x{}",
            names[i],
            render.width(),
            render.height(),
            gt.width(),
            gt.height()
        );
        let (p, s) = rayon::join(|| psnr(&render, &gt), || ssim(&render, &gt));
        let lp = |m: &std::result::Result<Lpips, String>| -> Result<Option<f64>> {
            match m {
                // Undefined on images this small: left out, and the report says why.
                Ok(model) if render.width().min(render.height()) < model.net().min_side() => Ok(None),
                Ok(model) => {
                    Ok(Some(model.distance(&render, &gt).with_context(|| {
                        format!("LPIPS-{} of `{}`", model.net().name(), names[i])
                    })?))
                }
                Err(_) => Ok(None),
            }
        };
        let lpips_alex = lp(&lpips.alex)?;
        let lpips_vgg = lp(&lpips.vgg)?;
        bar.inc(1);
        bar.set_message(format!("PSNR {p:.2}"));
        Ok(ImageScores {
            name: names[i].clone(),
            psnr: p,
            ssim: s,
            lpips_alex,
            lpips_vgg,
        })
    };
    let lpips_on = lpips.alex.is_ok() || lpips.vgg.is_ok();
    let per_image: Vec<ImageScores> = if lpips_on {
        (0..names.len()).map(score).collect::<Result<_>>()?
    } else {
        (0..names.len())
            .into_par_iter()
            .map(score)
            .collect::<Result<_>>()?
    };
    bar.finish_and_clear();
    // A net scores the set only when it scored every image.
    let mean_of = |model: &std::result::Result<Lpips, String>, scores: Vec<Option<f64>>| match model {
        Err(reason) => (None, Some(reason.clone())),
        Ok(m) => match scores.iter().copied().collect::<Option<Vec<f64>>>() {
            Some(all) => (Some(mean(all.into_iter())), None),
            None => (
                None,
                Some(format!(
                    "LPIPS-{} is undefined on images under {} px a side, and some of these are smaller",
                    m.net().name(),
                    m.net().min_side()
                )),
            ),
        },
    };
    let (lpips_alex, lpips_alex_unavailable) =
        mean_of(&lpips.alex, per_image.iter().map(|s| s.lpips_alex).collect());
    let (lpips_vgg, lpips_vgg_unavailable) =
        mean_of(&lpips.vgg, per_image.iter().map(|s| s.lpips_vgg).collect());
    let report = EvalReport {
        psnr: mean(per_image.iter().map(|s| s.psnr)),
        ssim: mean(per_image.iter().map(|s| s.ssim)),
        lpips_alex,
        lpips_vgg,
        lpips_alex_unavailable,
        lpips_vgg_unavailable,
        views: per_image.len(),
        per_image,
    };
    crate::errln!("{}", report.summary());
    Ok(report)
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.4}")).unwrap_or_else(|| "n/a".to_string())
}

impl EvalReport {
    /// One line: the means.
    pub fn summary(&self) -> String {
        format!(
            "evaluated {} views: PSNR {:.3} dB, SSIM {:.4}, LPIPS-alex {}, LPIPS-vgg {}",
            self.views,
            self.psnr,
            self.ssim,
            fmt_opt(self.lpips_alex),
            fmt_opt(self.lpips_vgg)
        )
    }

    /// A plain-text table: one row per image, then the mean, then why LPIPS is missing if it is.
    pub fn table(&self) -> String {
        let width = self
            .per_image
            .iter()
            .map(|s| s.name.len())
            .max()
            .unwrap_or(4)
            .max(4);
        let mut out = format!(
            "{:<width$}  {:>8}  {:>7}  {:>10}  {:>9}\n",
            "view", "PSNR", "SSIM", "LPIPS-alex", "LPIPS-vgg"
        );
        let row = |name: &str, p: f64, s: f64, a: Option<f64>, v: Option<f64>| {
            format!(
                "{name:<width$}  {p:>8.3}  {s:>7.4}  {:>10}  {:>9}\n",
                fmt_opt(a),
                fmt_opt(v)
            )
        };
        for s in &self.per_image {
            out += &row(&s.name, s.psnr, s.ssim, s.lpips_alex, s.lpips_vgg);
        }
        out += &row("mean", self.psnr, self.ssim, self.lpips_alex, self.lpips_vgg);
        for (net, why) in [
            ("alex", &self.lpips_alex_unavailable),
            ("vgg", &self.lpips_vgg_unavailable),
        ] {
            if let Some(why) = why {
                out += &format!("LPIPS-{net} unavailable: {why}\n");
            }
        }
        out
    }

    /// Writes the report as JSON atomically.
    pub fn write_json(&self, path: &Path) -> Result<()> {
        crate::io::atomic::write_json(path, self)
    }
}

/// Pairs the images of `renders` with those of `gt` by file stem (`r_0.png` ↔ `r_0.jpg`), loads ground
/// truth composited on `background`, and scores them. Every render needs a ground-truth image.
pub fn evaluate_dirs(
    renders: &Path,
    gt: &Path,
    background: [f32; 3],
    lpips: &LpipsModels,
) -> Result<EvalReport> {
    let rendered = crate::scene::list_images(renders)?;
    anyhow::ensure!(!rendered.is_empty(), "{} holds no images", renders.display());
    let truth = crate::scene::list_images(gt)?;
    let stem = |p: &Path| {
        p.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let pairs: Vec<(PathBuf, PathBuf)> = rendered
        .iter()
        .map(|r| {
            let want = stem(r);
            // A run's renders flatten the view's folder into the name (`test/r_0` → `test_r_0.png`), so
            // against the scene's `test/` folder the folder's name is a prefix to drop.
            let folder = gt.file_name().map(|f| format!("{}_", f.to_string_lossy()));
            let unprefixed = folder.as_deref().and_then(|f| want.strip_prefix(f));
            let g = truth
                .iter()
                .find(|g| stem(g) == want)
                .or_else(|| unprefixed.and_then(|u| truth.iter().find(|g| stem(g) == u)));
            let g = g.with_context(|| {
                format!(
                    "{} has no ground-truth image `{want}.*` in {}",
                    r.display(),
                    gt.display()
                )
            })?;
            Ok((r.clone(), g.clone()))
        })
        .collect::<Result<_>>()?;
    let names: Vec<String> = pairs
        .iter()
        .map(|(r, _)| {
            r.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    evaluate_pairs(
        &names,
        |i| {
            let (r, g) = &pairs[i];
            // Both upright, as a viewer compares them.
            let (stored, turn) = crate::io::photo::stored_size_and_orientation(r)?;
            let (w, h) = crate::io::photo::oriented_size(stored, turn);
            let render = crate::scene::load_rgb_resized(r, turn, background, w, h)?;
            let (stored, gt_turn) = crate::io::photo::stored_size_and_orientation(g)?;
            let (gw, gh) = crate::io::photo::oriented_size(stored, gt_turn);
            anyhow::ensure!(
                (gw, gh) == (w, h),
                "{} is {w}x{h} but its ground truth {} is {gw}x{gh}",
                r.display(),
                g.display()
            );
            Ok((
                render,
                crate::scene::load_rgb_resized(g, gt_turn, background, w, h)?,
            ))
        },
        lpips,
    )
}
