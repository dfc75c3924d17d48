//! `cknet eval` on a tiny model and data set.

mod common;

use cknet::config::Preset;
use cknet::data::{Dataset, Split};
use cknet::eval::{evaluate, EvalOptions};
use cknet::train::CHECKPOINT_FILE;

#[test]
fn eval_writes_every_step_the_plots_and_the_right_hold_last_error() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let run = common::tiny_run(data.path(), 5);
    let out = tempfile::tempdir().unwrap();
    let horizon = 6;
    let options = |out: &std::path::Path, reencode_every: usize| EvalOptions {
        model: run.path().join(CHECKPOINT_FILE),
        data: data.path().to_path_buf(),
        split: Split::Test,
        horizon,
        episodes: 2,
        start_every: 1000,
        pca_rank: 4,
        out: out.to_path_buf(),
        progress: false,
        precision: Default::default(),
        reencode_every,
    };
    let report = evaluate(&options(out.path(), 0)).unwrap();
    assert_eq!(report.windows, 2);
    for metric in [
        "image_mae",
        "latent_mae",
        "centroid_error_px",
        "state_error_position",
        "state_error_velocity",
    ] {
        let models = &report.metrics[metric];
        assert!(models.contains_key("cknet"), "{metric}");
        for curve in models.values() {
            assert_eq!(curve.mean.len(), horizon, "{metric}");
        }
    }
    for model in ["cknet", "hold-last", "mean-frame", "dmdc"] {
        assert!(
            report.metrics["image_mae"][model]
                .mean
                .iter()
                .all(|v| v.is_finite()),
            "{model}"
        );
    }
    // Re-encoded every 3 steps: the same windows and baselines; the model's rollout is the plain one
    // until step 3, whose latent is a re-encoding.
    let reencoded_out = tempfile::tempdir().unwrap();
    let reencoded = evaluate(&options(reencoded_out.path(), 3)).unwrap();
    assert_eq!(reencoded.reencode_every, 3);
    let mae = |r: &cknet::eval::Report, model: &str| r.metrics["latent_mae"][model].mean.clone();
    assert_eq!(mae(&reencoded, "hold-last"), mae(&report, "hold-last"));
    let (plain, re) = (mae(&report, "cknet"), mae(&reencoded, "cknet"));
    assert_eq!(plain[..2], re[..2], "steps 1 and 2 are not re-encoded");
    assert_ne!(plain[2], re[2], "step 3 is");
    let summary = std::fs::read_to_string(reencoded_out.path().join("summary.md")).unwrap();
    assert!(summary.contains("re-encoded every 3 steps"), "{summary}");

    // Hold-last by hand: the last observed frame (index c - 1 = 1) against frame 1 + i.
    let test = Dataset::open_split(data.path(), Split::Test).unwrap();
    for i in 1..=horizon {
        let by_hand: f64 = (0..2)
            .map(|e| {
                let (a, b) = (test.frame(e, 1), test.frame(e, 1 + i));
                a.iter()
                    .zip(b)
                    .map(|(x, y)| (*x as f64 - *y as f64).abs() / 255.0)
                    .sum::<f64>()
                    / a.len() as f64
            })
            .sum::<f64>()
            / 2.0;
        let got = report.metrics["image_mae"]["hold-last"].mean[i - 1];
        assert!((got - by_hand).abs() < 1e-6, "step {i}: {got} vs {by_hand}");
    }
    for file in [
        "mae_image.png",
        "mae_latent.png",
        "strip.png",
        "centroid_error.png",
        "eigenvalues.png",
    ] {
        let img = image::open(out.path().join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert!(img.width() > 10 && img.height() > 10);
    }
    let summary = std::fs::read_to_string(out.path().join("summary.md")).unwrap();
    assert!(summary.contains("| cknet |"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("report.json")).unwrap())
            .unwrap();
    assert_eq!(json["horizon"], horizon);
    let csv = std::fs::read_to_string(out.path().join("metrics.csv")).unwrap();
    assert!(csv.lines().count() > horizon * 4);
}

#[test]
fn eval_rejects_a_horizon_longer_than_the_episodes() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let run = common::tiny_run(data.path(), 1);
    let err = evaluate(&EvalOptions {
        model: run.path().join(CHECKPOINT_FILE),
        data: data.path().to_path_buf(),
        split: Split::Test,
        horizon: 500,
        episodes: 2,
        start_every: 10,
        pca_rank: 4,
        out: tempfile::tempdir().unwrap().path().to_path_buf(),
        progress: false,
        precision: Default::default(),
        reencode_every: 0,
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("lower --horizon"), "{err}");
}

#[test]
fn ablate_trains_and_evaluates_the_whole_grid() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let out = tempfile::tempdir().unwrap();
    let results = cknet::eval::ablate::ablate(&cknet::eval::ablate::AblateOptions {
        base: Preset::Tiny.config(),
        data: data.path().to_path_buf(),
        out: out.path().to_path_buf(),
        steps: 2,
        taus: [0.0, 0.1, 0.5],
        horizon: 4,
        episodes: 1,
        progress: false,
    })
    .unwrap();
    assert_eq!(results.len(), 18);
    assert!(results.iter().any(|(n, _)| n == "var_tl0.1_tp0.5"));
    let md = std::fs::read_to_string(out.path().join("ablation.md")).unwrap();
    assert_eq!(md.matches("| det_").count(), 9 * 3);
    assert!(out.path().join("ablation_image_mae.png").exists());
}
