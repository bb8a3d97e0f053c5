//! `nvs train SCENE --out RUN [...]`: 3DGS-MCMC training with pose refinement into a run folder
//! ([`crate::run::train`]).

use anyhow::Result;

pub use crate::run::TrainRequest as TrainArgs;

pub fn run(args: TrainArgs) -> Result<()> {
    let out = args.out.clone();
    let summary = crate::run::train(args)?;
    let (config, outcome) = (&summary.config, &summary.outcome);
    let memory = summary
        .peak_rss_mib
        .map(|m| format!(", peak memory {m:.0} MiB"))
        .unwrap_or_default();
    let quality = outcome
        .report
        .as_ref()
        .map(|r| {
            format!(
                "; test PSNR {:.2} dB, SSIM {:.4} over {} views",
                r.psnr, r.ssim, r.views
            )
        })
        .unwrap_or_default();
    let this_process = format!(
        "{:.1} s ({:.2} steps/s)",
        outcome.train_seconds, outcome.steps_per_second
    );
    // A resumed run says what this process trained and the run's training time in all.
    let timing = if outcome.start_step == 0 {
        format!("in {this_process}")
    } else {
        format!(
            "(steps {}–{} in {this_process}; {})",
            outcome.start_step,
            outcome.steps,
            match outcome.total_train_seconds {
                Some(total) => format!("{total:.1} s of training in all"),
                None => "the checkpoint resumed from does not record the earlier training time".into(),
            }
        )
    };
    crate::errln!(
        "{} {} of {} steps {timing}, {} Gaussians{memory}{quality} → {}",
        if outcome.interrupted {
            "stopped after"
        } else {
            "trained"
        },
        outcome.steps,
        config.steps,
        outcome.gaussians,
        out.display()
    );
    if outcome.interrupted {
        crate::errln!(
            "continue with: nvs train {} --out {} --resume",
            config.scene.display(),
            out.display()
        );
    }
    match summary.interrupted {
        Some(stop) => Err(stop.into()),
        None => Ok(()),
    }
}
