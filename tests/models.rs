//! The model repository: several checkpoints served by name, their sha256, and reloading them while
//! calls run (in-process daemon; one test sends SIGHUP to the real binary).

mod common;

use cknet::checkpoint::Checkpoint;
use cknet::config::Preset;
use cknet::infer::Inference;
use cknet::model::Precision;
use cknet::serve::pb;
use cknet::serve::repository::Repository;
use cknet::serve::ServeOptions;
use cknet::wire;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::Code;

/// Writes a fresh tiny checkpoint (weights from `seed`) to `path`, atomically; returns its sha256.
fn write_checkpoint(path: &Path, seed: u64) -> String {
    let mut config = Preset::Tiny.config();
    config.name = format!("tiny-{seed}");
    Checkpoint::fresh(config, seed).unwrap().save(path).unwrap();
    sha256(path)
}

fn sha256(path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap();
    ring::digest::digest(&ring::digest::SHA256, &bytes)
        .as_ref()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// An Encode request of one constant state of the tiny model, for `model`.
fn encode_request(model: &Inference, name: &str) -> pb::EncodeRequest {
    let m = &model.config.model;
    let state = vec![0.25f32; model.state_len()];
    pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(pb::frames::Source::Tensor(wire::tensor(
                &[m.stack, m.height, m.width],
                &state,
            ))),
        }),
        model: name.into(),
    }
}

fn latent_of(reply: &pb::EncodeResponse) -> Vec<f32> {
    wire::dense(reply.latent.as_ref().unwrap(), "latent")
        .unwrap()
        .values
}

fn expected_latent(path: &Path) -> Vec<f32> {
    let model = Inference::load(path).unwrap();
    model
        .encode(&vec![0.25f32; model.state_len()])
        .unwrap()
        .mean
}

#[tokio::test]
async fn a_model_dir_serves_every_checkpoint_by_name_with_its_sha256() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (
        dir.path().join("alpha.safetensors"),
        dir.path().join("beta.safetensors"),
    );
    let (sha_a, sha_b) = (write_checkpoint(&a, 1), write_checkpoint(&b, 2));
    std::fs::write(dir.path().join("notes.txt"), "not a model").unwrap();
    let models = Arc::new(Repository::open_dir(dir.path(), Some("beta"), Precision::F32).unwrap());
    let server = common::start_models(models, ServeOptions::default()).await;
    let mut client = server.client().await;

    let list = client
        .list_models(pb::ListModelsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(list.default_model, "beta");
    let listed: Vec<(&str, &str, bool)> = list
        .models
        .iter()
        .map(|m| (m.model.as_str(), m.sha256.as_str(), m.is_default))
        .collect();
    assert_eq!(
        listed,
        vec![
            ("alpha", sha_a.as_str(), false),
            ("beta", sha_b.as_str(), true)
        ]
    );

    // No name: the default; a name: that model. Each answers with its own weights.
    let default = client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (default.model.as_str(), default.name.as_str()),
        ("beta", "tiny-2")
    );
    let reference = Inference::load(&a).unwrap();
    for (name, path) in [("alpha", &a), ("beta", &b), ("", &b)] {
        let reply = client
            .encode(encode_request(&reference, name))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(latent_of(&reply), expected_latent(path), "model `{name}`");
    }

    let err = client
        .encode(encode_request(&reference, "gamma"))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    assert!(
        err.message().contains("gamma") && err.message().contains("alpha, beta"),
        "{}",
        err.message()
    );
    for call in [
        client
            .get_system_matrices(pb::GetSystemMatricesRequest {
                model: "gamma".into(),
            })
            .await
            .map(|_| ()),
        client
            .get_eigenvalues(pb::GetEigenvaluesRequest {
                model: "gamma".into(),
                ..Default::default()
            })
            .await
            .map(|_| ()),
    ] {
        assert_eq!(call.unwrap_err().code(), Code::NotFound);
    }
    server.shutdown().await;
}

#[test]
fn a_bad_model_dir_is_refused_at_start_naming_the_problem() {
    let empty = tempfile::tempdir().unwrap();
    let err = Repository::open_dir(empty.path(), None, Precision::F32)
        .err()
        .unwrap();
    assert!(err.to_string().contains("no *.safetensors"), "{err}");

    let dir = tempfile::tempdir().unwrap();
    write_checkpoint(&dir.path().join("alpha.safetensors"), 1);
    let err = Repository::open_dir(dir.path(), Some("beta"), Precision::F32)
        .err()
        .unwrap();
    assert!(err.to_string().contains("`beta`") && err.to_string().contains("alpha"));

    std::fs::write(dir.path().join("broken.safetensors"), b"not a checkpoint").unwrap();
    let err = Repository::open_dir(dir.path(), None, Precision::F32)
        .err()
        .unwrap();
    assert!(err.to_string().contains("broken"), "{err}");
}

#[test]
fn a_reload_swaps_changed_files_keeps_the_old_version_of_broken_ones_and_spares_calls_in_flight() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (
        dir.path().join("alpha.safetensors"),
        dir.path().join("beta.safetensors"),
    );
    let sha_a = write_checkpoint(&a, 1);
    let sha_b = write_checkpoint(&b, 2);
    let repo = Repository::open_dir(dir.path(), Some("alpha"), Precision::F32).unwrap();
    assert_eq!(repo.reload(), Default::default(), "nothing changed");

    // A call that started on alpha keeps its version through the reload.
    let in_flight = repo.get("alpha").unwrap();
    let sha_a2 = write_checkpoint(&a, 3);
    let report = repo.reload();
    assert_eq!(report.loaded, vec!["alpha".to_string()]);
    assert_eq!(in_flight.sha256, sha_a);
    assert_eq!(repo.get("alpha").unwrap().sha256, sha_a2);
    assert_eq!(repo.get("beta").unwrap().sha256, sha_b, "untouched");

    // Garbage over beta: the old beta keeps serving and the failure is reported.
    std::fs::write(&b, b"half a file").unwrap();
    let report = repo.reload();
    assert_eq!(report.failed.len(), 1, "{report:?}");
    assert_eq!(report.failed[0].0, "beta");
    assert_eq!(repo.get("beta").unwrap().sha256, sha_b);

    // A new file appears, beta goes; the default stays even when its file is gone.
    let sha_c = write_checkpoint(&dir.path().join("gamma.safetensors"), 4);
    std::fs::remove_file(&b).unwrap();
    std::fs::remove_file(&a).unwrap();
    let report = repo.reload();
    assert_eq!(report.loaded, vec!["gamma".to_string()]);
    assert_eq!(report.removed, vec!["beta".to_string()]);
    assert_eq!(repo.get("gamma").unwrap().sha256, sha_c);
    assert_eq!(repo.get("").unwrap().sha256, sha_a2);
    assert!(repo.get("beta").is_err());
}

/// A directory's models come back from a reload in the precision the daemon started with (they
/// once came back in the built-in f32).
#[test]
fn a_reload_keeps_the_daemons_precision() {
    for precision in Precision::onednn_ones_here("a_reload_keeps_the_daemons_precision") {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        write_checkpoint(&path, 1);
        let repo = Repository::open_dir(dir.path(), None, precision).unwrap();
        assert_eq!(repo.get("m").unwrap().precision, precision);
        assert_eq!(repo.get("m").unwrap().model.net.precision(), precision);
        write_checkpoint(&path, 2);
        assert_eq!(repo.reload().loaded, vec!["m".to_string()]);
        let served = repo.get("m").unwrap();
        assert_eq!(served.precision, precision);
        assert_eq!(served.model.net.precision(), precision);
        assert!(served.precision_reason.starts_with(&precision.to_string()));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn reloading_under_load_fails_no_call() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    write_checkpoint(&path, 1);
    let before = expected_latent(&path);
    let models = Arc::new(Repository::open_dir(dir.path(), None, Precision::F32).unwrap());
    let options = ServeOptions {
        reload_interval: Some(Duration::from_millis(20)),
        ..Default::default()
    };
    let server = common::start_models(models, options).await;
    let reference = server.model.clone();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (ok, failed) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let mut callers = Vec::new();
    for _ in 0..4 {
        let mut client = server.client().await;
        let (stop, ok, failed, reference) =
            (stop.clone(), ok.clone(), failed.clone(), reference.clone());
        callers.push(tokio::spawn(async move {
            let mut seen = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                match client.encode(encode_request(&reference, "m")).await {
                    Ok(reply) => {
                        ok.fetch_add(1, Ordering::Relaxed);
                        let z = latent_of(&reply.into_inner());
                        if seen.last() != Some(&z) {
                            seen.push(z);
                        }
                    }
                    Err(status) => {
                        failed.fetch_add(1, Ordering::Relaxed);
                        eprintln!("failed call: {status:?}");
                    }
                }
            }
            seen
        }));
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let calls_before = ok.load(Ordering::Relaxed);
    let new_sha = write_checkpoint(&path, 2);
    let after = expected_latent(&path);
    let mut client = server.client().await;
    let started = Instant::now();
    loop {
        let info = client
            .get_model_info(pb::GetModelInfoRequest::default())
            .await
            .unwrap()
            .into_inner();
        if info.sha256 == new_sha {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "the new file was not picked up"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let calls_at_swap = ok.load(Ordering::Relaxed);
    tokio::time::sleep(Duration::from_millis(300)).await;
    stop.store(true, Ordering::Relaxed);
    let mut switched = 0;
    for caller in callers {
        // Each caller saw the old model's answer, then only the new one's: never a mix, never back.
        let seen = caller.await.unwrap();
        assert_eq!(seen.first(), Some(&before));
        assert!(seen.len() <= 2, "{} distinct answers", seen.len());
        if seen.len() == 2 {
            assert_eq!(seen[1], after);
            switched += 1;
        }
    }
    assert!(switched > 0, "no caller saw the new model");
    assert_eq!(failed.load(Ordering::Relaxed), 0, "failed calls");
    assert!(calls_before > 0 && ok.load(Ordering::Relaxed) > calls_at_swap);
    server.shutdown().await;
}

#[test]
fn sighup_makes_the_daemon_reload() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    write_checkpoint(&path, 1);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let addr = format!("127.0.0.1:{port}");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
        .args([
            "serve",
            "--reload-interval",
            "0",
            "--addr",
            &addr,
            "--model-dir",
        ])
        .arg(dir.path())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let sha = |runtime: &tokio::runtime::Runtime| {
        runtime.block_on(async {
            let started = Instant::now();
            loop {
                if let Ok(mut c) =
                    pb::cknet_client::CknetClient::connect(format!("http://{addr}")).await
                {
                    if let Ok(info) = c.get_model_info(pb::GetModelInfoRequest::default()).await {
                        return info.into_inner().sha256;
                    }
                }
                assert!(started.elapsed() < Duration::from_secs(30), "no daemon");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        })
    };
    let first = sha(&runtime);
    let new_sha = write_checkpoint(&path, 2);
    assert_ne!(first, new_sha);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(sha(&runtime), first, "no polling with --reload-interval 0");
    // SAFETY: signalling a child process we own.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGHUP) }, 0);
    let started = Instant::now();
    while sha(&runtime) != new_sha {
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "SIGHUP did not reload"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    child.wait().unwrap();
}

#[test]
fn a_repository_on_onednn_serves_the_f32_models_frames_within_its_rounding() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.safetensors");
    write_checkpoint(&path, 4);
    let frames = |precision: Precision| {
        let repo = Repository::open_file(&path, precision)?;
        let model = repo.get("tiny").unwrap().model.clone();
        let z = vec![0.3f32; model.latent() * 2];
        Ok::<_, cknet::serve::repository::Error>(model.decode(&z, &|| false).unwrap())
    };
    let exact = frames(Precision::F32).unwrap();
    // bf16 rounds every operand to 8 significant bits; oneDNN's f32 only sums in another order.
    let here = Precision::onednn_ones_here("a_repository_on_onednn_serves_the_f32_models_frames");
    for (precision, tolerance) in [(Precision::Bf16, 0.01), (Precision::F32Onednn, 1e-5)] {
        let other = match frames(precision) {
            Ok(f) => f,
            // Where it cannot run, loading is refused, saying why (the library, or the CPU).
            Err(e) => {
                assert!(!here.contains(&precision), "{precision} runs here but: {e}");
                let why = format!("{e:?}");
                assert!(why.contains("libdnnl") || why.contains("this CPU"), "{why}");
                continue;
            }
        };
        let worst = exact
            .iter()
            .zip(&other)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst < tolerance, "{precision}: {worst}");
        if precision == Precision::Bf16 {
            assert!(worst > 0.0, "bf16 gave f32's frames exactly");
        }
    }
}
