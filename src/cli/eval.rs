//! `nvs eval RUN` (re)computes `RUN/metrics.json` from the test views; `nvs eval --renders DIR --gt DIR`
//! scores a folder of renders against a folder of ground-truth images. PSNR, SSIM, LPIPS-alex and
//! LPIPS-vgg (null with the reason when the trunk weights are missing), as a table and JSON.

use std::path::PathBuf;

use anyhow::{Result, bail};

use crate::metrics::eval::{LpipsModels, LpipsOptions, evaluate_dirs};
use crate::run::RunFolder;

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// A run folder of `nvs train` (its config.json names the scene).
    pub run: Option<PathBuf>,
    /// Score the images of this folder instead of rendering a run (with --gt).
    #[arg(long, requires = "gt", conflicts_with = "run")]
    pub renders: Option<PathBuf>,
    /// Ground-truth images, matched to --renders by file stem.
    #[arg(long, requires = "renders")]
    pub gt: Option<PathBuf>,
    /// JSON output for --renders/--gt (default: DIR/metrics.json of the renders).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Background the ground truth's transparent pixels are composited on in --renders mode.
    #[arg(long, value_enum, default_value = "white")]
    pub background: crate::run::BackgroundArg,
    /// Skip LPIPS (reported as null).
    #[arg(long)]
    pub no_lpips: bool,
    /// torchvision AlexNet checkpoint (default: $TORCH_HOME/hub/checkpoints/alexnet-owt-7be5be79.pth).
    #[arg(long)]
    pub alex_weights: Option<PathBuf>,
    /// torchvision VGG16 checkpoint (default: $TORCH_HOME/hub/checkpoints/vgg16-397923af.pth).
    #[arg(long)]
    pub vgg_weights: Option<PathBuf>,
    /// Print the per-image table.
    #[arg(long)]
    pub table: bool,
    /// Optimise the run's test cameras again, from their estimated start, with this many steps per
    /// view (the run's other test-pose settings), instead of scoring the cameras the run ended with.
    #[arg(long, conflicts_with = "renders")]
    pub test_pose_steps: Option<usize>,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let lpips = LpipsModels::load(&LpipsOptions {
        disabled: args.no_lpips,
        alex_trunk: args.alex_weights.clone(),
        vgg_trunk: args.vgg_weights.clone(),
    });
    if let (Some(renders), Some(gt)) = (&args.renders, &args.gt) {
        let report = evaluate_dirs(renders, gt, args.background.rgb(), &lpips)?;
        let json = args.json.clone().unwrap_or_else(|| renders.join("metrics.json"));
        report.write_json(&json)?;
        crate::outln!("{}", report.table().trim_end());
        crate::errln!("{} → {}", report.summary(), json.display());
        return Ok(());
    }
    let Some(run) = &args.run else {
        bail!("give a run folder, or --renders DIR --gt DIR")
    };
    let run = RunFolder::new(run);
    let report = crate::run::evaluate::evaluate_run(&run, args.test_pose_steps, &lpips)?;
    if args.table {
        crate::outln!("{}", report.table().trim_end());
    } else {
        crate::outln!(
            "{:>8}  {:>7}  {:>10}  {:>9}  {:>5}",
            "PSNR",
            "SSIM",
            "LPIPS-alex",
            "LPIPS-vgg",
            "views"
        );
        let opt = |v: Option<f64>| v.map(|v| format!("{v:.4}")).unwrap_or_else(|| "n/a".into());
        crate::outln!(
            "{:>8.3}  {:>7.4}  {:>10}  {:>9}  {:>5}",
            report.psnr,
            report.ssim,
            opt(report.lpips_alex),
            opt(report.lpips_vgg),
            report.views
        );
        for (net, why) in [
            ("alex", &report.lpips_alex_unavailable),
            ("vgg", &report.lpips_vgg_unavailable),
        ] {
            if let Some(why) = why {
                crate::outln!("LPIPS-{net} unavailable: {why}");
            }
        }
    }
    crate::errln!("{} → {}", report.summary(), run.metrics().display());
    Ok(())
}
