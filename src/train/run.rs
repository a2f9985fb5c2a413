//! Driving a training run: resume, the step loop with progress, periodic checkpoints,
//! validation with best-model selection, time and step limits, and the loss-curve plot.
//!
//! Files in the output directory: `config.json`, `log.jsonl` (one line per step, plus
//! validation lines), `checkpoint.safetensors` (latest, for `--resume`), `best.safetensors`
//! and `last.safetensors` (weights only, loadable with `--weights`), `loss.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use super::TrainError;
use super::data::TrainData;
use super::trainer::{JsonlLog, StepRecord, TrainConfig, Trainer};
use super::validate::{Validator, validation_branch};
use crate::cancel::CancelFlag;
use crate::eval::geodesic_error::DistanceCache;
use crate::eval::{Axes, write_line_plot};

/// Bookkeeping of a run (not part of the training configuration: changing these does not
/// change the steps taken).
#[derive(Clone, Debug)]
pub struct RunOptions {
    pub out_dir: PathBuf,
    pub resume: bool,
    /// Weights a new run starts from (a model file or another run's checkpoint) instead of
    /// the seeded initialization; ignored when resuming.
    pub init: Option<PathBuf>,
    /// Another run's checkpoint a new run continues from with different loss settings
    /// ([`Trainer::branch`]); its log up to the branch step is copied into this run's log.
    /// Ignored when resuming.
    pub branch_from: Option<PathBuf>,
    pub checkpoint_every: u64,
    pub val_every: u64,
    pub val_pairs: usize,
    pub val_landmarks: usize,
    /// Stop once the run has taken this many steps in total.
    pub max_steps: Option<u64>,
    /// Stop (with a checkpoint) after this long in this process.
    pub max_seconds: Option<f64>,
    pub geodesic_cache: Option<PathBuf>,
    pub progress: bool,
}

/// What a run did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RunSummary {
    pub steps_total: u64,
    pub steps_this_run: u64,
    /// Median seconds per step in this run.
    pub median_step_seconds: f64,
    pub last_val: Option<f64>,
    pub best_val: Option<(f64, u64)>,
    pub finished: bool,
}

#[derive(serde::Serialize)]
struct ValRecord {
    step: u64,
    val_error: f64,
    val_pairs: usize,
    seconds: f64,
}

/// Steps the progress bar counts to: every epoch's pairs, or `--max-steps` when that stops the
/// run first.
fn progress_total(epoch_steps: u64, max_steps: Option<u64>) -> u64 {
    max_steps.map_or(epoch_steps, |m| m.min(epoch_steps))
}

/// Runs (or resumes) training of `cfg` on `data`; `stop` ends it early with a checkpoint.
pub fn run_training(
    cfg: TrainConfig,
    data: &TrainData,
    opts: &RunOptions,
    stop: &CancelFlag,
) -> Result<RunSummary, TrainError> {
    let out = &opts.out_dir;
    let io = |p: &Path, e: std::io::Error| TrainError::Checkpoint {
        path: p.display().to_string(),
        message: e.to_string(),
    };
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let ckpt = out.join("checkpoint.safetensors");
    let mut trainer = Trainer::new(cfg)?;
    if ckpt.is_file() {
        if !opts.resume {
            return Err(TrainError::Checkpoint {
                path: ckpt.display().to_string(),
                message: "a run exists here; pass --resume to continue it or choose another --out"
                    .into(),
            });
        }
        trainer.resume(&ckpt)?;
        tracing::info!(
            step = trainer.state.step,
            epoch = trainer.state.epoch,
            "resumed"
        );
    } else if let Some(from) = &opts.branch_from {
        trainer.branch(from)?;
        let parent_log = from.with_file_name("log.jsonl");
        let log_path = out.join("log.jsonl");
        if parent_log.is_file() && !log_path.exists() {
            std::fs::copy(&parent_log, &log_path).map_err(|e| io(&log_path, e))?;
        }
        tracing::info!(from = %from.display(), step = trainer.state.step, "branched");
    } else if let Some(init) = &opts.init {
        trainer.load_weights(init)?;
        tracing::info!(init = %init.display(), "initialized from weights");
    }
    let config_path = out.join("config.json");
    std::fs::write(&config_path, trainer.config_json()).map_err(|e| io(&config_path, e))?;
    let log_path = out.join("log.jsonl");
    let mut log = JsonlLog::open(&log_path, trainer.state.step)?;
    let validator = Validator::new(
        data,
        opts.val_pairs,
        opts.val_landmarks,
        &DistanceCache::new(opts.geodesic_cache.clone()),
        validation_branch(trainer.cfg.in_channels),
    )?;

    let n_pairs = data.pairs.len();
    let total = progress_total((trainer.cfg.epochs * n_pairs) as u64, opts.max_steps);
    let bar = if opts.progress {
        ProgressBar::new(total)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) =
        ProgressStyle::with_template("epoch {msg} [{bar:30}] {pos}/{len} {per_sec} ETA {eta}")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_position(trainer.state.step);

    let started = Instant::now();
    let (mut times, mut last_val) = (Vec::new(), None);
    let mut finished = false;
    loop {
        let out_of_time = opts
            .max_seconds
            .is_some_and(|s| started.elapsed().as_secs_f64() >= s);
        let out_of_steps = opts.max_steps.is_some_and(|m| trainer.state.step >= m);
        if out_of_time || out_of_steps || stop.is_cancelled() {
            break;
        }
        let Some(p) = trainer.next_pair(n_pairs) else {
            finished = true;
            break;
        };
        let (x, y) = data.pairs[p];
        let rec: StepRecord = trainer.step(data, x, y)?;
        times.push(rec.seconds);
        log.write(&rec)?;
        bar.set_message(format!(
            "{} loss {:.3} (deform {:.3})",
            rec.epoch, rec.loss.total, rec.loss.deform
        ));
        bar.set_position(rec.step);
        if rec.step.is_multiple_of(opts.checkpoint_every.max(1)) {
            trainer.save(&ckpt)?;
            plot_losses(&log_path, &out.join("loss.png"))?;
        }
        if opts.val_every > 0 && rec.step.is_multiple_of(opts.val_every) && validator.n_pairs() > 0
        {
            last_val = Some(validate(&mut trainer, &validator, data, &mut log, out)?);
        }
    }
    bar.finish_and_clear();
    // A signal asks for a quick exit: checkpoint only, no final validation.
    if !stop.is_cancelled()
        && validator.n_pairs() > 0
        && trainer
            .state
            .best_val
            .is_none_or(|(_, at)| at != trainer.state.step)
        && !times.is_empty()
    {
        last_val = Some(validate(&mut trainer, &validator, data, &mut log, out)?);
    }
    trainer.save(&ckpt)?;
    trainer.save_model(&out.join("last.safetensors"), &[])?;
    plot_losses(&log_path, &out.join("loss.png"))?;
    times.sort_by(f64::total_cmp);
    Ok(RunSummary {
        steps_total: trainer.state.step,
        steps_this_run: times.len() as u64,
        median_step_seconds: times.get(times.len() / 2).copied().unwrap_or(f64::NAN),
        last_val,
        best_val: trainer.state.best_val,
        finished,
    })
}

fn validate(
    trainer: &mut Trainer,
    validator: &Validator,
    data: &TrainData,
    log: &mut JsonlLog,
    out: &Path,
) -> Result<f64, TrainError> {
    let t0 = Instant::now();
    let err = validator.evaluate(&trainer.net, data)?;
    log.write(&ValRecord {
        step: trainer.state.step,
        val_error: err,
        val_pairs: validator.n_pairs(),
        seconds: t0.elapsed().as_secs_f64(),
    })?;
    if trainer.state.best_val.is_none_or(|(best, _)| err < best) {
        trainer.state.best_val = Some((err, trainer.state.step));
        trainer.save_model(
            &out.join("best.safetensors"),
            &[("val_error", format!("{err:.4}"))],
        )?;
    }
    Ok(err)
}

/// Smoothed loss terms (moving mean over 50 steps) and validation error against the step.
pub fn plot_losses(log_path: &Path, png: &Path) -> Result<(), TrainError> {
    let text = std::fs::read_to_string(log_path).unwrap_or_default();
    let names = ["total", "bij", "orth", "align", "deform"];
    let mut steps = Vec::new();
    let mut series: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let (mut val_steps, mut val) = (Vec::new(), Vec::new());
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let step = v.get("step").and_then(|s| s.as_f64()).unwrap_or(f64::NAN);
        if let Some(e) = v.get("val_error").and_then(|e| e.as_f64()) {
            val_steps.push(step);
            val.push(e);
        } else if let Some(loss) = v.get("loss") {
            steps.push(step);
            for (i, n) in names.iter().enumerate() {
                series[i].push(loss.get(*n).and_then(|x| x.as_f64()).unwrap_or(f64::NAN));
            }
        }
    }
    let smooth = |v: &[f64]| -> Vec<f64> {
        let w = 50usize;
        (0..v.len())
            .map(|i| {
                let lo = i.saturating_sub(w - 1);
                v[lo..=i].iter().sum::<f64>() / (i - lo + 1) as f64
            })
            .collect()
    };
    let smoothed: Vec<Vec<f64>> = series.iter().map(|s| smooth(s)).collect();
    let val_label = "val error x100";
    let mut curves: Vec<(&str, &[f64], &[f64])> = names
        .iter()
        .zip(&smoothed)
        .map(|(n, s)| (*n, steps.as_slice(), s.as_slice()))
        .collect();
    curves.push((val_label, val_steps.as_slice(), val.as_slice()));
    let axes = Axes::fit("step", "loss", &curves);
    write_line_plot(png, &axes, &curves).map_err(|e| TrainError::Checkpoint {
        path: png.display().to_string(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_progress_bar_stops_at_max_steps() {
        assert_eq!(super::progress_total(800, None), 800);
        assert_eq!(super::progress_total(800, Some(50)), 50);
        assert_eq!(super::progress_total(800, Some(5000)), 800);
    }
}
