//! The model, its losses, training, checkpoints and resume, on tiny synthetic data.

mod common;

use candle_core::{DType, Device, Tensor};
use cknet::checkpoint::Checkpoint;
use cknet::config::Preset;
use cknet::model::{init::fresh_model, EncoderKind};
use cknet::train::{train, ScheduleChanges, TrainOptions, CHECKPOINT_FILE, METRICS_FILE};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

fn options(data: &Path, out: &Path, steps: usize) -> TrainOptions {
    let mut config = Preset::Tiny.config();
    config.train.steps = steps;
    TrainOptions {
        config,
        data: data.to_path_buf(),
        out: out.to_path_buf(),
        resume: false,
        schedule: ScheduleChanges {
            steps: Some(steps),
            ..Default::default()
        },
        progress: false,
        stop: Arc::new(AtomicBool::new(false)),
        max_steps_this_run: None,
        init_from: None,
    }
}

fn metrics(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join(METRICS_FILE))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn every_block_has_the_configured_shape() {
    let dev = Device::Cpu;
    for preset in [Preset::Cartpole, Preset::Mountaincar, Preset::Tiny] {
        let mut cfg = preset.config().model;
        for kind in [EncoderKind::Deterministic, EncoderKind::Variational] {
            cfg.encoder = kind;
            let (_, model) = fresh_model(&cfg, 0, &dev).unwrap();
            let n = 3;
            let x = Tensor::rand(0f32, 1.0, (cfg.stack, n, cfg.height, cfg.width), &dev).unwrap();
            let enc = model.encode_cm(&x).unwrap();
            assert_eq!(enc.mean.dims(), &[n, cfg.latent]);
            assert_eq!(enc.log_sigma.is_some(), kind == EncoderKind::Variational);
            let y = model.decode_cm(&enc.mean).unwrap();
            assert_eq!(y.dims(), &[cfg.out_channels, n, cfg.height, cfg.width]);
            let u = Tensor::zeros((n, 5, cfg.controls), DType::F32, &dev).unwrap();
            assert_eq!(
                model.rollout(&enc.mean, Some(&u), 5).unwrap().dims(),
                &[n, 6, cfg.latent]
            );
        }
    }
}

#[test]
fn variational_inference_uses_the_mean() {
    let dev = Device::Cpu;
    let mut cfg = Preset::Tiny.config().model;
    cfg.encoder = EncoderKind::Variational;
    let (_, model) = fresh_model(&cfg, 3, &dev).unwrap();
    let x = Tensor::rand(0f32, 1.0, (cfg.stack, 2, cfg.height, cfg.width), &dev).unwrap();
    let a = model.encode_cm(&x).unwrap();
    let b = model.encode_cm(&x).unwrap();
    let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(v(&a.mean), v(&b.mean));
    let zero = Tensor::zeros(a.mean.dims(), DType::F32, &dev).unwrap();
    assert_eq!(v(&a.sample(&zero).unwrap()), v(&a.mean));
    let ones = Tensor::ones(a.mean.dims(), DType::F32, &dev).unwrap();
    let sampled = v(&a.sample(&ones).unwrap());
    let sigma: Vec<f32> = v(a.log_sigma.as_ref().unwrap())
        .iter()
        .map(|l| l.exp())
        .collect();
    for ((s, m), sg) in sampled.iter().zip(v(&a.mean)).zip(sigma) {
        assert!((s - (m + sg)).abs() < 1e-6);
    }
}

#[test]
fn loss_decreases_on_a_short_run() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let out = tempfile::tempdir().unwrap();
    let summary = train(options(data.path(), out.path(), 60)).unwrap();
    assert_eq!(summary.steps, 60);
    let m = metrics(out.path());
    assert_eq!(m.len(), 60);
    let total = |i: usize| m[i]["total"].as_f64().unwrap();
    let first: f64 = (0..5).map(total).sum::<f64>() / 5.0;
    let last: f64 = (55..60).map(total).sum::<f64>() / 5.0;
    assert!(last < 0.7 * first, "loss went from {first} to {last}");
    assert!(m[59]["val_loss"].as_f64().is_some());
    assert!(m[59]["kalman_rank"].as_u64().is_some());
    // The curves are redrawn at each validation: a 900×520 PNG with the first line's colour in it.
    let curves = image::open(out.path().join(cknet::train::CURVES_FILE))
        .unwrap()
        .to_rgb8();
    assert_eq!(curves.dimensions(), (900, 520));
    let drawn = curves.pixels().filter(|p| p.0 == [31, 119, 180]).count();
    assert!(drawn > 100, "{drawn} pixels of the linearity line");
}

#[test]
fn the_onednn_runs_train_as_the_f32_run_does() {
    use cknet::model::Precision;
    let here = Precision::onednn_ones_here("the_onednn_runs_train_as_the_f32_run_does");
    if here.is_empty() {
        return;
    }
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let run = |precision: Precision| {
        let out = tempfile::tempdir().unwrap();
        let mut o = options(data.path(), out.path(), 40);
        o.config.train.precision = precision;
        train(o).unwrap();
        let m = metrics(out.path());
        let config = std::fs::read_to_string(out.path().join("config.toml")).unwrap();
        let mean = |r: std::ops::Range<usize>| {
            r.clone()
                .map(|i| m[i]["total"].as_f64().unwrap())
                .sum::<f64>()
                / r.len() as f64
        };
        (mean(0..5), mean(35..40), config)
    };
    let (f32_first, f32_last, _) = run(Precision::F32);
    // (precision, start within, end within): bf16 rounds every product's operands; oneDNN's f32
    // only sums in another order, which 40 steps of Adam amplify a little.
    for (precision, start, end) in [
        (Precision::Bf16, 0.01, 0.1),
        (Precision::F32Onednn, 1e-4, 0.01),
    ] {
        if !here.contains(&precision) {
            continue;
        }
        let (first, last, config) = run(precision);
        assert!(
            config.contains(&format!("precision = \"{precision}\"")),
            "{config}"
        );
        assert!(
            last < 0.7 * first,
            "{precision} loss went from {first} to {last}"
        );
        assert!(
            (first - f32_first).abs() < start * f32_first,
            "{precision}: {first} vs {f32_first}"
        );
        assert!(
            (last - f32_last).abs() < end * f32_last,
            "{precision}: {last} vs {f32_last}"
        );
    }
}

#[test]
fn checkpoint_round_trip_is_bit_exact_and_resume_matches_an_uninterrupted_run() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let full = tempfile::tempdir().unwrap();
    train(options(data.path(), full.path(), 20)).unwrap();

    let split = tempfile::tempdir().unwrap();
    let mut first = options(data.path(), split.path(), 20);
    first.max_steps_this_run = Some(7);
    assert_eq!(train(first).unwrap().steps, 7);
    let mut second = options(data.path(), split.path(), 20);
    second.resume = true;
    assert_eq!(train(second).unwrap().steps, 20);

    let (a, b) = (metrics(full.path()), metrics(split.path()));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        for key in ["linear", "recon", "pred", "total", "val_loss"] {
            assert_eq!(x[key], y[key], "step {} {key}", x["step"]);
        }
    }
    let dev = Device::Cpu;
    let ca = Checkpoint::load(&full.path().join(CHECKPOINT_FILE), &dev).unwrap();
    let cb = Checkpoint::load(&split.path().join(CHECKPOINT_FILE), &dev).unwrap();
    assert_eq!(ca.provenance.steps, 20);
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for (name, t) in &ca.tensors {
        assert_eq!(
            flat(t),
            flat(&cb.tensors[name]),
            "{name} differs after resume"
        );
    }
    // Save → load is bit-exact, metadata included.
    let path = full.path().join("copy.safetensors");
    ca.save(&path).unwrap();
    let again = Checkpoint::load(&path, &dev).unwrap();
    assert_eq!(again.config, ca.config);
    assert_eq!(again.provenance, ca.provenance);
    for (name, t) in &ca.tensors {
        let (x, y) = (flat(t), flat(&again.tensors[name]));
        assert!(
            x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "{name}"
        );
    }
    assert_eq!(std::fs::read(&path).unwrap(), ca.to_bytes().unwrap());
}

#[test]
fn corrupt_and_foreign_checkpoints_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let dev = Device::Cpu;
    let ckpt = common::fresh_checkpoint(Preset::Tiny.config(), 0);
    let path = dir.path().join("c.safetensors");
    ckpt.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 100]).unwrap();
    let err = Checkpoint::load(&path, &dev).unwrap_err().to_string();
    assert!(err.contains("not a cknet checkpoint"), "{err}");
    // A dataset file is a safetensors file too, but not a checkpoint.
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let err = Checkpoint::load(&data.path().join("val.safetensors"), &dev)
        .unwrap_err()
        .to_string();
    assert!(err.contains("no 'cknet-checkpoint' entry"), "{err}");
    // Weights that do not fit the config.
    let mut wrong = ckpt.clone();
    wrong.config.model.latent = 5;
    wrong.save(&path).unwrap();
    let err = Checkpoint::load(&path, &dev).unwrap_err().to_string();
    assert!(err.contains("do not fit the config"), "{err}");
}

#[test]
fn a_nan_loss_stops_training_and_keeps_the_last_checkpoint() {
    let (good, bad) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    common::synthetic_dataset(good.path(), false);
    common::synthetic_dataset(bad.path(), true);
    let out = tempfile::tempdir().unwrap();
    train(options(good.path(), out.path(), 10)).unwrap();
    let before = std::fs::read(out.path().join(CHECKPOINT_FILE)).unwrap();
    let mut resumed = options(bad.path(), out.path(), 40);
    resumed.resume = true;
    let err = train(resumed).unwrap_err().to_string();
    assert!(
        err.contains("became NaN") && err.contains("step 10"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(out.path().join(CHECKPOINT_FILE)).unwrap(),
        before
    );
}

#[test]
fn an_existing_run_is_not_overwritten_and_dataset_mismatch_is_named() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let out = tempfile::tempdir().unwrap();
    train(options(data.path(), out.path(), 2)).unwrap();
    let err = train(options(data.path(), out.path(), 2))
        .unwrap_err()
        .to_string();
    assert!(err.contains("--resume"), "{err}");
    let other = tempfile::tempdir().unwrap();
    let mut opts = options(data.path(), other.path(), 2);
    opts.config.model.height = 32;
    let err = train(opts).unwrap_err().to_string();
    assert!(err.contains("frames are 16x16"), "{err}");
}

#[test]
fn an_unforced_model_trains_and_a_stop_request_saves_a_checkpoint() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let out = tempfile::tempdir().unwrap();
    let mut opts = options(data.path(), out.path(), 50);
    opts.config.model.controls = 0;
    // Stop requested before the first step (Ctrl-C sets this flag): one step, then a checkpoint.
    opts.stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let summary = train(opts).unwrap();
    assert!(summary.interrupted);
    assert_eq!(summary.steps, 1);
    let ckpt = Checkpoint::load(&out.path().join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
    assert_eq!(ckpt.provenance.steps, 1);
    assert_eq!(ckpt.config.model.controls, 0);
    assert!(!ckpt.tensors.contains_key(cknet::model::B_NAME));
    let model = ckpt.model(&Device::Cpu).unwrap();
    let z = Tensor::zeros((1, 4), DType::F32, &Device::Cpu).unwrap();
    assert_eq!(model.rollout(&z, None, 3).unwrap().dims(), &[1, 4, 4]);
}

#[test]
fn init_from_starts_a_new_run_from_the_weights_of_another() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let first = common::tiny_run(data.path(), 6);
    let first_ckpt = first.path().join(CHECKPOINT_FILE);
    let a = Checkpoint::load(&first_ckpt, &Device::Cpu).unwrap();

    // A second stage with longer prediction windows and a learning rate too small to move an f32
    // weight: its checkpoint after one step must hold the first run's weights exactly.
    let second = tempfile::tempdir().unwrap();
    let mut opts = options(data.path(), second.path(), 1);
    opts.config.train.pred_steps += 2;
    opts.config.train.learning_rate = 1e-30;
    opts.init_from = Some(first_ckpt.clone());
    train(opts).unwrap();
    let b = Checkpoint::load(&second.path().join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
    assert_eq!(b.provenance.steps, 1);
    let recorded = b.provenance.init_from.as_deref().unwrap();
    assert!(recorded.contains("step 6"), "{recorded}");
    // The first run's folder is absolute; the record keeps only its name and the file's.
    let folder = first.path().file_name().unwrap().to_string_lossy();
    assert!(
        recorded.starts_with(&format!("{folder}/{CHECKPOINT_FILE} ")),
        "{recorded}"
    );
    assert_eq!(b.config.train.pred_steps, a.config.train.pred_steps + 2);
    for (name, t) in &a.tensors {
        let (x, y) = (
            t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.tensors[name]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
        );
        assert_eq!(x, y, "{name}");
    }

    // A different architecture is refused and the field is named; so is a shorter latent.
    for (change, field) in [
        (
            &(|m: &mut cknet::model::ModelConfig| m.mlp_hidden = vec![24]) as &dyn Fn(&mut _),
            "mlp_hidden",
        ),
        (&|m: &mut cknet::model::ModelConfig| m.latent -= 1, "latent"),
        (
            &|m: &mut cknet::model::ModelConfig| {
                m.latent += 2;
                m.conv_channels = vec![4, 4];
            },
            "conv_channels",
        ),
    ] {
        let third = tempfile::tempdir().unwrap();
        let mut opts = options(data.path(), third.path(), 1);
        change(&mut opts.config.model);
        opts.init_from = Some(first_ckpt.clone());
        let err = train(opts).unwrap_err().to_string();
        assert!(err.contains(field), "{err}");
        assert!(!third.path().join(CHECKPOINT_FILE).exists());
    }
}

#[test]
fn cknet_train_init_from_continues_the_checkpoints_network_unless_a_preset_names_another() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let dir = tempfile::tempdir().unwrap();
    // A first run whose network is not the preset's: three stacked frames.
    let mut config = Preset::Tiny.config();
    config.model.stack = 3;
    config.train.steps = 2;
    let config_file = dir.path().join("three.toml");
    std::fs::write(&config_file, toml::to_string(&config).unwrap()).unwrap();
    let train_cli = |args: &[&str], out: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
            .args(["train", "--quiet", "--data"])
            .arg(data.path())
            .arg("--out")
            .arg(dir.path().join(out))
            .args(args)
            .output()
            .unwrap()
    };
    let first = train_cli(&["--config", config_file.to_str().unwrap()], "first");
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let init = dir.path().join("first").join(CHECKPOINT_FILE);
    let init = init.to_str().unwrap();

    // Without --preset or --config the second stage takes the checkpoint's network and the
    // flags' training settings.
    let second = train_cli(
        &["--init-from", init, "--steps", "1", "--linear-steps", "3"],
        "second",
    );
    assert!(
        second.status.success(),
        "{}",
        String::from_utf8_lossy(&second.stderr)
    );
    let b = Checkpoint::load(
        &dir.path().join("second").join(CHECKPOINT_FILE),
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(b.config.model.stack, 3);
    assert_eq!(b.config.train.linear_steps, 3);

    // A preset that names another network is refused, and the field is named.
    let third = train_cli(
        &["--preset", "tiny", "--init-from", init, "--steps", "1"],
        "third",
    );
    assert!(!third.status.success());
    let err = String::from_utf8_lossy(&third.stderr);
    assert!(
        err.contains("stack") && err.contains("--init-from"),
        "{err}"
    );
}

#[test]
fn init_from_a_shorter_latent_widens_it_and_keeps_the_old_system() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let first = common::tiny_run(data.path(), 6);
    let first_ckpt = first.path().join(CHECKPOINT_FILE);
    let a = Checkpoint::load(&first_ckpt, &Device::Cpu).unwrap();
    let l = a.config.model.latent;

    let wide = tempfile::tempdir().unwrap();
    let mut opts = options(data.path(), wide.path(), 1);
    opts.config.model.latent = l + 2;
    opts.config.train.learning_rate = 1e-30;
    opts.init_from = Some(first_ckpt);
    train(opts).unwrap();
    let b = Checkpoint::load(&wide.path().join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
    assert_eq!(b.config.model.latent, l + 2);
    let recorded = b.provenance.init_from.as_deref().unwrap();
    assert!(
        recorded.contains(&format!("latent widened from {l} to {}", l + 2)),
        "{recorded}"
    );
    // The old block of A, and no coupling from the new states into the old ones (the one step at
    // a rate of 1e-30 moves a zero to about 1e-30, and nothing else).
    let (old_a, new_a) = (&a.tensors["koopman.A"], &b.tensors["koopman.A"]);
    let rows = |t: &Tensor| t.to_vec2::<f32>().unwrap();
    let (old_a, new_a) = (rows(old_a), rows(new_a));
    for i in 0..l {
        assert_eq!(&new_a[i][..l], &old_a[i][..], "row {i} of A");
        assert!(
            new_a[i][l..].iter().all(|&v| v.abs() < 1e-20),
            "row {i} of A couples new states in"
        );
    }
    // The encoder's convolutions are the trained ones.
    assert_eq!(
        a.tensors["encoder.conv0.weight"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        b.tensors["encoder.conv0.weight"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    );
}

/// Fine-tunes a 4-step tiny run for 4 more steps under `set`; (the fine-tune's directory and
/// checkpoint, the names of the tensors that moved, how many tensors there are).
fn fine_tune(
    set: impl Fn(&mut cknet::config::TrainConfig),
) -> (tempfile::TempDir, Checkpoint, Vec<String>, usize) {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let first = common::tiny_run(data.path(), 4);
    let first_ckpt = first.path().join(CHECKPOINT_FILE);
    let a = Checkpoint::load(&first_ckpt, &Device::Cpu).unwrap();
    let second = tempfile::tempdir().unwrap();
    let mut opts = options(data.path(), second.path(), 4);
    set(&mut opts.config.train);
    opts.init_from = Some(first_ckpt);
    train(opts).unwrap();
    let b = Checkpoint::load(&second.path().join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
    let values = |c: &Checkpoint, name: &str| {
        c.tensors[name]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let moved = a
        .tensors
        .keys()
        .filter(|name| values(&a, name) != values(&b, name))
        .cloned()
        .collect();
    (second, b, moved, a.tensors.len())
}

/// A fresh run (no --init-from) under `set` is refused, and the error names `setting`.
fn refused_without_init_from(set: impl Fn(&mut cknet::config::TrainConfig), setting: &str) {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let fresh = tempfile::tempdir().unwrap();
    let mut opts = options(data.path(), fresh.path(), 4);
    set(&mut opts.config.train);
    let err = train(opts).unwrap_err().to_string();
    assert!(
        err.contains(setting) && err.contains("--init-from"),
        "{err}"
    );
}

/// The tiny preset under `set` fails validation with an error that names every one of `settings`.
fn config_refused(set: impl Fn(&mut cknet::config::TrainConfig), settings: &[&str]) {
    let mut config = Preset::Tiny.config();
    set(&mut config.train);
    let err = config.validate().unwrap_err();
    assert!(settings.iter().all(|s| err.contains(s)), "{err}");
}

const SYSTEM: [&str; 2] = [cknet::model::A_NAME, cknet::model::B_NAME];

#[test]
fn system_only_moves_a_and_b_and_nothing_else_under_the_long_object_term() {
    let long = |object: f64| {
        move |t: &mut cknet::config::TrainConfig| {
            t.system_only = true;
            let lp = &mut t.long_prediction;
            (lp.weight, lp.steps, lp.frames, lp.windows, lp.object) = (1.0, 4, 2, 2, object);
        }
    };
    let (dir, b, moved, _) = fine_tune(long(1.0));
    assert!(b.config.train.system_only, "the setting is recorded");
    assert_eq!(b.config.train.long_prediction.object, 1.0);
    assert_eq!(moved, SYSTEM.map(String::from).to_vec());
    // The first step scores the same windows before any update: the object term adds to the loss.
    let first_long = |dir: &Path| metrics(dir)[0]["long_prediction"].as_f64().unwrap();
    let (plain, ..) = fine_tune(long(0.0));
    let (with, without) = (first_long(dir.path()), first_long(plain.path()));
    assert!(with > without && without > 0.0, "{with} vs {without}");

    refused_without_init_from(|t| t.system_only = true, "system_only");
    config_refused(
        |t| (t.system_only, t.freeze_system) = (true, true),
        &["system_only", "freeze_system"],
    );
}

#[test]
fn freeze_system_keeps_a_and_b_while_the_encoder_and_decoder_learn() {
    let (_, b, moved, all) = fine_tune(|t| t.freeze_system = true);
    assert!(b.config.train.freeze_system, "the setting is recorded");
    for name in SYSTEM {
        assert!(
            !moved.iter().any(|m| m == name),
            "{name} changed under --freeze-system"
        );
    }
    // Four steps at the tiny preset's rate move every other weight.
    assert_eq!(moved.len(), all - 2, "moved: {moved:?}");

    // Without --init-from, A and B would stay at their random start: refused.
    refused_without_init_from(|t| t.freeze_system = true, "freeze_system");

    // A penalty on A's growth has nothing to act on then: refused, both settings named.
    config_refused(
        |t| (t.freeze_system, t.growth.weight) = (true, 1.0),
        &["growth.weight", "freeze_system"],
    );
}

#[test]
fn a_weight_average_is_what_the_run_validates_and_checkpoints_and_training_steps_as_without_it() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let (steps, decay) = (12, 0.8);
    let dev = Device::Cpu;
    let weights = |dir: &Path| {
        Checkpoint::load(&dir.join(CHECKPOINT_FILE), &dev)
            .unwrap()
            .tensors
    };
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let run_options = |out: &Path, ema: f64| {
        let mut o = options(data.path(), out, steps);
        o.config.train.plateau.patience = 0;
        o.config.train.ema_decay = ema;
        o
    };
    // Without the average, one step per invocation: the raw weights after every step.
    let plain = tempfile::tempdir().unwrap();
    let mut after = Vec::new();
    for k in 0..=steps {
        let mut o = run_options(plain.path(), 0.0);
        o.resume = k > 0;
        o.max_steps_this_run = Some(usize::from(k > 0));
        train(o).unwrap();
        after.push(weights(plain.path()));
    }
    // The average by hand, from the weights after step `from`.
    let hand_average = |from: usize| {
        let mut avg: std::collections::BTreeMap<String, Vec<f32>> = after[from]
            .iter()
            .map(|(n, t)| (n.clone(), flat(t)))
            .collect();
        for w in &after[from + 1..] {
            for (name, v) in avg.iter_mut() {
                for (a, x) in v.iter_mut().zip(flat(&w[name])) {
                    *a = *a * decay as f32 + x * (1.0 - decay) as f32;
                }
            }
        }
        avg
    };
    // The largest relative difference between a checkpoint's weights and `expected`.
    let off_by = |ckpt: &Checkpoint, expected: &std::collections::BTreeMap<String, Vec<f32>>| {
        ckpt.tensors
            .iter()
            .map(|(name, t)| {
                flat(t)
                    .iter()
                    .zip(&expected[name])
                    .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
                    .fold(0.0f32, f32::max)
            })
            .fold(0.0f32, f32::max)
    };

    // With it, interrupted and resumed on the way.
    let averaged = tempfile::tempdir().unwrap();
    let mut first = run_options(averaged.path(), decay);
    first.max_steps_this_run = Some(5);
    train(first).unwrap();
    let mut second = run_options(averaged.path(), decay);
    second.resume = true;
    assert_eq!(train(second).unwrap().steps, steps);

    let ckpt = Checkpoint::load(&averaged.path().join(CHECKPOINT_FILE), &dev).unwrap();
    assert_eq!(
        ckpt.config.train.ema_decay, decay,
        "the setting is recorded"
    );
    let worst = off_by(&ckpt, &hand_average(0));
    assert!(worst < 1e-6, "checkpoint off the average by {worst:e}");
    // The raw weights in the optimizer file are the plain run's, bit for bit: the average
    // changes what is validated and kept, not how the run steps.
    let optim = averaged.path().join(cknet::train::optimizer_file(steps));
    let bytes = std::fs::read(&optim).unwrap();
    let (state, _) =
        cknet::checkpoint::decode_tensors(&optim, &bytes, "cknet-optimizer", &dev).unwrap();
    let last = &after[steps];
    for (name, t) in last {
        assert_eq!(flat(&state[&format!("w.{name}")]), flat(t), "raw {name}");
        assert_ne!(
            flat(&ckpt.tensors[name]),
            flat(t),
            "{name} is the raw weight"
        );
    }
    let (m_plain, m_avg) = (metrics(plain.path()), metrics(averaged.path()));
    assert_eq!(m_plain.len(), steps);
    for (x, y) in m_plain.iter().zip(&m_avg) {
        assert_eq!(x["total"], y["total"], "step {}", x["step"]);
    }
    let val = |m: &[serde_json::Value]| m[steps - 1]["val_loss"].as_f64().unwrap();
    assert_ne!(val(&m_plain), val(&m_avg), "validation sees the average");

    // A plain run resumed with the average switched on: the average starts at its checkpoint
    // (step 5 here), and its raw weights still step as the plain run's.
    let switched = tempfile::tempdir().unwrap();
    let mut first = run_options(switched.path(), 0.0);
    first.max_steps_this_run = Some(5);
    train(first).unwrap();
    let mut second = run_options(switched.path(), 0.0);
    second.resume = true;
    second.schedule.ema_decay = Some(decay);
    train(second).unwrap();
    let ckpt = Checkpoint::load(&switched.path().join(CHECKPOINT_FILE), &dev).unwrap();
    assert_eq!(ckpt.config.train.ema_decay, decay);
    let worst = off_by(&ckpt, &hand_average(5));
    assert!(worst < 1e-6, "switched-on average off by {worst:e}");
}

#[test]
fn the_mode_anchor_keeps_the_starting_systems_largest_mode_while_the_rest_learns() {
    use cknet::train::anchor::{ModeAnchor, ANCHOR_FILE};
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let first = common::tiny_run(data.path(), 4);
    let first_ckpt = first.path().join(CHECKPOINT_FILE);
    let start = Checkpoint::load(&first_ckpt, &Device::Cpu).unwrap();
    let a0 = start.tensors[cknet::model::A_NAME].clone();
    let b0 = start.tensors.get(cknet::model::B_NAME).cloned();
    let spectrum = |a: &Tensor| {
        let rows = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (a64, _) = cknet::analysis::matrices_from_rows(&rows, &[], a.dim(0).unwrap(), 0);
        cknet::analysis::eigenvalues(&a64, 1.0).unwrap()
    };
    // The tiny model's A need not have a growing mode: anchor its largest, whatever it is.
    let largest = spectrum(&a0)[0].clone();
    let min_modulus = largest.magnitude - 1e-6;
    let reference = ModeAnchor::of(&a0, b0.as_ref(), min_modulus).unwrap();

    // The same fine-tune with and without the anchor; how far each moved the anchored modes.
    let fine_tune = |anchored: bool, growth: f64| {
        let out = tempfile::tempdir().unwrap();
        let mut opts = options(data.path(), out.path(), 12);
        opts.config.train.anchor.enabled = anchored;
        opts.config.train.growth.weight = growth;
        opts.config.train.anchor.min_modulus = min_modulus;
        opts.init_from = Some(first_ckpt.clone());
        train(opts).unwrap();
        let ckpt = Checkpoint::load(&out.path().join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
        let a = ckpt.tensors[cknet::model::A_NAME].clone();
        let b = ckpt.tensors.get(cknet::model::B_NAME);
        let moved = reference.deviation(&a, b).unwrap();
        (out, ckpt, a, moved)
    };
    let (_, _, _, free) = fine_tune(false, 0.0);
    let (anchored_run, ckpt, a, anchored) = fine_tune(true, 0.0);
    assert!(free > 1e-6, "the free fine-tune moves the mode: {free:.3e}");
    assert!(anchored < 1e-9, "anchored: {anchored:.3e}");
    // Its eigenvalue is still one of A's, while A as a whole has learned.
    let kept = spectrum(&a)
        .iter()
        .map(|e| (e.re - largest.re).hypot(e.im - largest.im))
        .fold(f64::INFINITY, f64::min);
    assert!(kept < 1e-4, "nearest eigenvalue {kept:.3e} away");
    let changed = (&a - &a0).unwrap().abs().unwrap().max_all().unwrap();
    assert!(
        changed.to_scalar::<f32>().unwrap() > 1e-4,
        "the rest of A still learns"
    );
    assert!(ckpt.config.train.anchor.enabled, "the setting is recorded");

    // The growth penalty then sees only the other modes: it cannot move the anchored one, which
    // it would push inside the unit circle were it growing.
    let (penalised, _, a, moved) = fine_tune(true, 10.0);
    assert!(
        moved < 1e-9,
        "anchored under the growth penalty: {moved:.3e}"
    );
    assert!(
        spectrum(&a)
            .iter()
            .any(|e| (e.re - largest.re).hypot(e.im - largest.im) < 1e-4),
        "the anchored eigenvalue stays"
    );
    assert!(metrics(penalised.path())
        .iter()
        .all(|m| m["growth"].is_number()));

    // A resume keeps the subspace the run started with (not the moved A's).
    let kept = std::fs::read(anchored_run.path().join(ANCHOR_FILE)).unwrap();
    let mut opts = options(data.path(), anchored_run.path(), 14);
    opts.resume = true;
    train(opts).unwrap();
    assert_eq!(
        std::fs::read(anchored_run.path().join(ANCHOR_FILE)).unwrap(),
        kept
    );
    assert_eq!(metrics(anchored_run.path()).len(), 14);
    let resumed =
        Checkpoint::load(&anchored_run.path().join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
    let (a, b) = (
        &resumed.tensors[cknet::model::A_NAME],
        resumed.tensors.get(cknet::model::B_NAME),
    );
    assert!(reference.deviation(a, b).unwrap() < 1e-9);

    // Without --init-from there is no trained A to keep; with A frozen nothing to anchor.
    refused_without_init_from(|t| t.anchor.enabled = true, "anchor");
    config_refused(
        |t| (t.freeze_system, t.anchor.enabled) = (true, true),
        &["anchor.enabled", "freeze_system"],
    );
}

#[test]
fn a_validation_plateau_cuts_the_rate_then_stops_the_run_as_converged_and_resume_continues_it() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    // No validation can be 99 % better than the best: validation 1 sets the best, 2 cuts the rate to
    // 1/2 (allowed: min_scale 0.5), 3 would cut it to 1/4, so the run converges at step 30 of 60.
    let opts = |out: &Path| {
        let mut o = options(data.path(), out, 60);
        o.config.train.plateau = cknet::config::Plateau {
            patience: 1,
            min_improvement: 0.99,
            factor: 0.5,
            min_scale: 0.5,
            ..Default::default()
        };
        o
    };
    let full = tempfile::tempdir().unwrap();
    let summary = train(opts(full.path())).unwrap();
    assert!(summary.converged && !summary.interrupted);
    assert_eq!(summary.steps, 30);
    let m = metrics(full.path());
    assert_eq!(m.len(), 30);
    let lr = |i: usize| m[i]["lr"].as_f64().unwrap();
    let base = Preset::Tiny.config().train.learning_rate;
    assert_eq!((lr(19), lr(20), lr(29)), (base, base * 0.5, base * 0.5));
    let ckpt = Checkpoint::load(&full.path().join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
    assert!(ckpt.provenance.converged);
    assert_eq!(ckpt.provenance.steps, 30);

    // Resumed as it is, a converged run stays done; a lower floor allows one more cut (validation
    // 4) and the run converges again at validation 5.
    let mut again = opts(full.path());
    again.resume = true;
    let done = train(again).unwrap();
    assert!(done.converged && done.steps == 30 && metrics(full.path()).len() == 30);
    let mut further = opts(full.path());
    further.resume = true;
    further.schedule.plateau_min_scale = Some(0.25);
    let more = train(further).unwrap();
    assert!(more.converged);
    assert_eq!(more.steps, 50);
    let lr_more = metrics(full.path())[40]["lr"].as_f64().unwrap();
    assert_eq!(lr_more, base * 0.25);

    // Cut off after the rate cut: the resumed run keeps the cut rate and converges at the same step.
    let split = tempfile::tempdir().unwrap();
    let mut first = opts(split.path());
    first.max_steps_this_run = Some(25);
    assert!(!train(first).unwrap().converged);
    let mut second = opts(split.path());
    second.resume = true;
    second.schedule.name = Some("renamed".into());
    let resumed = train(second).unwrap();
    assert!(resumed.converged);
    assert_eq!(resumed.steps, 30);
    let renamed = Checkpoint::load(&split.path().join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
    assert_eq!(renamed.config.name, "renamed");
    let n = metrics(split.path());
    for (x, y) in m.iter().zip(&n) {
        assert_eq!(x["lr"], y["lr"], "step {}", x["step"]);
        assert_eq!(x["total"], y["total"], "step {}", x["step"]);
    }
}

#[test]
fn curves_draws_stages_one_after_the_other_and_names_a_run_without_metrics() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let (first, second) = (
        common::tiny_run(data.path(), 10),
        common::tiny_run(data.path(), 10),
    );
    let out = tempfile::tempdir().unwrap();
    let png = out.path().join("stages.png");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
        .arg("curves")
        .args([first.path(), second.path()])
        .arg("--out")
        .arg(&png)
        .status()
        .unwrap();
    assert!(status.success());
    assert_eq!(image::open(&png).unwrap().width(), 900);

    let empty = tempfile::tempdir().unwrap();
    let failed = std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
        .arg("curves")
        .arg(empty.path())
        .output()
        .unwrap();
    assert!(!failed.status.success());
    let err = String::from_utf8_lossy(&failed.stderr);
    assert!(
        err.contains(&*empty.path().to_string_lossy()) && err.contains("metrics.jsonl"),
        "{err}"
    );
}

#[test]
fn long_horizon_validation_is_logged_and_can_decide_the_plateau() {
    use cknet::config::{LongValidation, PlateauMetric};
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let out = tempfile::tempdir().unwrap();
    let mut o = options(data.path(), out.path(), 20);
    o.config.train.val_every = 10;
    o.config.train.long_validation = LongValidation {
        steps: 20,
        windows: 4,
    };
    o.config.train.plateau.metric = PlateauMetric::LongLatent;
    train(o).unwrap();
    let m = metrics(out.path());
    assert!(m[8].get("long").is_none(), "only validations carry it");
    let mut means = Vec::new();
    for row in [&m[9], &m[19]] {
        let long = &row["long"];
        assert_eq!(long["steps"], serde_json::json!([10, 20]), "{long}");
        let mae: Vec<f64> = long["latent_mae"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert!(mae.iter().all(|v| v.is_finite() && *v > 0.0), "{mae:?}");
        for share in long["within_3px"].as_array().unwrap() {
            assert!((0.0..=1.0).contains(&share.as_f64().unwrap()));
        }
        means.push(mae.iter().sum::<f64>() / mae.len() as f64);
    }
    // The plateau rule watched the long-horizon latent MAE: its best is the lowest of those means.
    let bytes = std::fs::read(out.path().join("optimizer-20.safetensors")).unwrap();
    let header = cknet::tensorfile::read_header(&bytes, "cknet-optimizer").unwrap();
    let best = header.payload["plateau"]["best"].as_f64().unwrap();
    let lowest = means.iter().copied().fold(f64::INFINITY, f64::min);
    assert!((best - lowest).abs() < 1e-12, "{best} vs {means:?}");

    // Watching a long-horizon figure without the long validation is refused; so is a horizon no val
    // episode is long enough for.
    let refused = |change: &dyn Fn(&mut TrainOptions)| {
        let out = tempfile::tempdir().unwrap();
        let mut o = options(data.path(), out.path(), 5);
        change(&mut o);
        train(o).unwrap_err().to_string()
    };
    let err = refused(&|o| o.config.train.plateau.metric = PlateauMetric::LongObject);
    assert!(err.contains("long_validation.steps"), "{err}");
    let err = refused(&|o| o.config.train.long_validation.steps = 500);
    assert!(err.contains("no val episode"), "{err}");
}

/// A MountainCar dataset from the simulator at the tiny preset's 16×16, with paired branches.
fn paired_dataset(dir: &Path, pairs: Option<cknet::data::collect::PairBranches>) {
    let mut preprocess = cknet::env::EnvKind::MountainCar.default_preprocess();
    (preprocess.height, preprocess.width) = (16, 16);
    cknet::data::collect(&cknet::data::CollectOptions {
        env: cknet::env::EnvKind::MountainCar,
        out: dir.to_path_buf(),
        episodes: Some(5),
        seed: 1,
        preprocess,
        steps: Some((20, 30)),
        holds: None,
        pairs,
        start: None,
        progress: false,
    })
    .unwrap();
}

#[test]
fn the_pair_loss_is_the_unexplained_share_of_the_control_effect() {
    use cknet::train::loss::{pair_difference, Batch};
    let dev = Device::Cpu;
    let cfg = Preset::Tiny.config().model;
    let (vars, model) = fresh_model(&cfg, 3, &dev).unwrap();
    let (p, k) = (3, 6);
    let frames = |seed: f64| {
        let start = Tensor::rand(0f32, 1.0, (p, cfg.stack, 16, 16), &dev).unwrap();
        let rest = (Tensor::rand(0f32, 1.0, (p, k, 16, 16), &dev).unwrap() * seed).unwrap();
        Tensor::cat(&[start, rest], 1).unwrap()
    };
    let plus_frames = frames(1.0);
    // The minus branch shares the first stacked state and differs after it.
    let minus_frames = Tensor::cat(
        &[
            plus_frames.narrow(1, 0, cfg.stack).unwrap(),
            frames(0.5).narrow(1, cfg.stack, k).unwrap(),
        ],
        1,
    )
    .unwrap();
    let controls = |v: f32| Some(Tensor::full(v, (p, k, 1), &dev).unwrap());
    let plus = Batch {
        frames: plus_frames.clone(),
        controls: controls(1.0),
    };
    let minus = Batch {
        frames: minus_frames,
        controls: controls(-1.0),
    };
    let value = |m: &cknet::model::Cknet, a: &Batch, b: &Batch| {
        pair_difference(m, a, b)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let trained = value(&model, &plus, &minus);
    assert!(
        trained.is_finite() && (trained - 1.0).abs() > 1e-3,
        "{trained}"
    );
    // With B = 0 both rollouts coincide: the model predicts no response, the loss is exactly 1.
    let b = vars.data().lock().unwrap()[cknet::model::B_NAME].clone();
    b.set(&b.zeros_like().unwrap()).unwrap();
    assert!((value(&model, &plus, &minus) - 1.0).abs() < 1e-5);
    // The same frames under the same controls: nothing to explain, nothing unexplained.
    let same = Batch {
        frames: plus_frames,
        controls: controls(1.0),
    };
    assert_eq!(value(&model, &plus, &same), 0.0);
}

#[test]
fn the_pair_loss_trains_on_paired_branches_and_is_refused_without_them() {
    let spec = cknet::data::collect::PairBranches {
        count: 6,
        steps: 10,
        min_hold: 4,
        max_hold: 8,
        prefix: 4,
    };
    let data = tempfile::tempdir().unwrap();
    paired_dataset(data.path(), Some(spec));
    let out = tempfile::tempdir().unwrap();
    let mut o = options(data.path(), out.path(), 40);
    o.config.train.pairs.weight = 1.0;
    o.config.train.pairs.steps = 8;
    train(o).unwrap();
    let m = metrics(out.path());
    let pair: Vec<f64> = m.iter().map(|r| r["pair"].as_f64().unwrap()).collect();
    assert!(pair.iter().all(|v| v.is_finite() && *v >= 0.0), "{pair:?}");
    let (first, last) = (
        pair[..5].iter().sum::<f64>() / 5.0,
        pair[35..].iter().sum::<f64>() / 5.0,
    );
    assert!(last < 0.8 * first, "pair loss went from {first} to {last}");
    let config = std::fs::read_to_string(out.path().join("config.toml")).unwrap();
    assert!(config.contains("[train.pairs]"), "{config}");

    // Data without pairs, or a window longer than the branches, is refused naming the flag.
    let plain = tempfile::tempdir().unwrap();
    paired_dataset(plain.path(), None);
    for (dir, steps, says) in [
        (plain.path(), 8, "collect with --pairs"),
        (data.path(), 11, "lower --pair-steps"),
    ] {
        let out = tempfile::tempdir().unwrap();
        let mut o = options(dir, out.path(), 5);
        o.config.train.pairs.weight = 1.0;
        o.config.train.pairs.steps = steps;
        let err = train(o).unwrap_err().to_string();
        assert!(err.contains("--pair-weight") && err.contains(says), "{err}");
    }
}

#[test]
fn a_curriculum_trains_its_stages_in_order_and_resumes_where_it_stopped() {
    use cknet::train::curriculum::{stage_dir, train_curriculum};
    use std::sync::atomic::Ordering;
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let out = tempfile::tempdir().unwrap();
    let windows = [2, 4];
    let steps = 6;
    // Nothing to resume in an empty folder, and the error says so.
    let empty = tempfile::tempdir().unwrap();
    let mut o = options(data.path(), empty.path(), steps);
    o.resume = true;
    let err = train_curriculum(o, &windows).unwrap_err().to_string();
    assert!(err.contains("no curriculum to resume"), "{err}");
    // Stopped at once: the first stage takes one step, saves and the curriculum says so.
    let o = options(data.path(), out.path(), steps);
    o.stop.store(true, Ordering::SeqCst);
    let first = train_curriculum(o, &windows).unwrap();
    assert!(first.interrupted);
    assert_eq!(first.stages.len(), 1);
    assert_eq!(first.stages[0].run.steps, 1);
    // Without --resume the folder is not overwritten; with other windows it is not continued.
    let err = train_curriculum(options(data.path(), out.path(), steps), &windows).unwrap_err();
    assert!(err.to_string().contains("--resume"), "{err}");
    let mut o = options(data.path(), out.path(), steps);
    o.resume = true;
    let err = train_curriculum(o, &[2, 8]).unwrap_err();
    assert!(err.to_string().contains("[2, 4]"), "{err}");
    // Resumed: the first stage finishes, the second starts from its weights.
    let mut o = options(data.path(), out.path(), steps);
    o.resume = true;
    let done = train_curriculum(o, &windows).unwrap();
    assert!(!done.interrupted);
    assert_eq!(done.stages.len(), 2);
    let load = |i: usize| {
        let dir = stage_dir(out.path(), i, windows[i]);
        assert_eq!(metrics(&dir).len(), steps, "stage {i}: one line per step");
        Checkpoint::load(&dir.join(CHECKPOINT_FILE), &Device::Cpu).unwrap()
    };
    let (one, two) = (load(0), load(1));
    assert_eq!(one.provenance.steps, steps);
    assert_eq!(two.provenance.steps, steps);
    assert_eq!(
        (one.config.train.pred_steps, one.config.train.linear_steps),
        (2, 2)
    );
    assert_eq!(
        (two.config.train.pred_steps, two.config.train.linear_steps),
        (4, 4)
    );
    // The batch keeps the frames per step: 4 windows of 2 steps, then 2 of 4.
    assert_eq!(one.config.train.batch_size, 4);
    assert_eq!(two.config.train.batch_size, 2);
    let init = two.provenance.init_from.as_deref().unwrap();
    assert!(init.contains("stage1-p2"), "{init}");
    assert!(out.path().join(cknet::train::CURVES_FILE).exists());
    let last = stage_dir(out.path(), 1, 4).join(CHECKPOINT_FILE);
    assert_eq!(done.checkpoint(), Some(last.as_path()));
    // Resuming a finished curriculum trains nothing more.
    let mut o = options(data.path(), out.path(), steps);
    o.resume = true;
    let again = train_curriculum(o, &windows).unwrap();
    assert!(again.stages.iter().all(|s| s.run.last.is_none()));
}

/// The read-out term asks the encoder for the recorded state through the `--init-from`
/// checkpoint's read-out: it is logged every step, training lowers it, the run's checkpoints carry
/// that read-out unchanged and a resumed run asks for the same one; a checkpoint without a
/// read-out is refused with what to do.
#[test]
fn the_readout_term_asks_for_the_init_checkpoints_readout_and_keeps_it() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let first = common::tiny_run(data.path(), 4);
    let first_ckpt = first.path().join(CHECKPOINT_FILE);
    let run = |init: &Path, out: &Path, steps: usize| {
        let mut opts = options(data.path(), out, steps);
        opts.config.train.readout_weight = 10.0;
        opts.init_from = Some(init.to_path_buf());
        train(opts)
    };

    let refused = tempfile::tempdir().unwrap();
    let err = run(&first_ckpt, refused.path(), 2).unwrap_err().to_string();
    assert!(
        err.contains("no read-out") && err.contains("cknet readout"),
        "{err}"
    );

    let mut ckpt = Checkpoint::load(&first_ckpt, &Device::Cpu).unwrap();
    let train_split =
        cknet::data::Dataset::open_split(data.path(), cknet::data::Split::Train).unwrap();
    let outputs = cknet::analysis::readout::Output::columns(&train_split.meta.system.states);
    let model = cknet::infer::Inference::from_checkpoint(ckpt.clone()).unwrap();
    let fitted =
        cknet::eval::fit_readout(&model, &train_split, &outputs, Default::default()).unwrap();
    ckpt.readout = Some(fitted.clone());
    let with_readout = first.path().join("with-readout.safetensors");
    ckpt.save(&with_readout).unwrap();

    let out = tempfile::tempdir().unwrap();
    run(&with_readout, out.path(), 12).unwrap();
    let terms: Vec<f64> = metrics(out.path())
        .iter()
        .map(|m| {
            m["readout"]
                .as_f64()
                .expect("the term is logged every step")
        })
        .collect();
    assert!(terms.iter().all(|t| t.is_finite() && *t > 0.0), "{terms:?}");
    let (head, tail) = (
        terms[..3].iter().sum::<f64>(),
        terms[9..].iter().sum::<f64>(),
    );
    assert!(tail < head, "training did not lower the term: {terms:?}");
    let saved = |dir: &Path| {
        Checkpoint::load(&dir.join(CHECKPOINT_FILE), &Device::Cpu)
            .unwrap()
            .readout
    };
    assert_eq!(saved(out.path()).as_ref(), Some(&fitted));

    let mut resume = options(data.path(), out.path(), 14);
    resume.resume = true;
    train(resume).unwrap();
    assert_eq!(saved(out.path()).as_ref(), Some(&fitted));
    assert_eq!(metrics(out.path()).len(), 14);
    assert!(metrics(out.path())[13]["readout"].as_f64().is_some());
}
