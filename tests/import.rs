//! `cknet import`: a generated episode folder of a system cknet has never seen, through the whole path
//! (dataset → tiny model → read-out and task → served → Plan), and every bad input refused, naming
//! the file and the row or frame, with nothing written.

mod common;

use cknet::data::{import, Dataset, ImportOptions, Split};
use cknet::env::{CropBand, Preprocess};
use std::path::Path;

const EPISODES: usize = 6;
const FRAMES: usize = 14;

/// A "slider" system: a dark square moving on a light 48×32 frame, two controls (push, spin) in
/// [-2, 2] and [0, 1], one state column (its position).
fn write_recording(dir: &Path) {
    std::fs::write(
        dir.join("meta.json"),
        r#"{"name": "slider", "dt": 0.05,
            "controls": [{"name": "push", "low": -2, "high": 2}, {"name": "spin", "low": 0, "high": 1}]}"#,
    )
    .unwrap();
    for e in 0..EPISODES {
        let ep = dir.join(format!("ep{e:02}"));
        std::fs::create_dir_all(&ep).unwrap();
        let mut x = 4.0 + e as f64;
        let mut controls = String::from("push,spin\n");
        let mut states = String::from("position\n");
        for t in 0..FRAMES {
            let img = image::RgbImage::from_fn(48, 32, |c, r| {
                let inside = (c as f64 - x).abs() < 3.0 && (12..20).contains(&r);
                if inside {
                    image::Rgb([20, 20, 20])
                } else {
                    image::Rgb([230, 230, 230])
                }
            });
            // Gray JPEGs in one episode, RGB PNGs elsewhere: both are accepted.
            let path = if e == 1 {
                ep.join(format!("{t:06}.jpg"))
            } else {
                ep.join(format!("{t:06}.png"))
            };
            if e == 1 {
                image::DynamicImage::ImageRgb8(img)
                    .to_luma8()
                    .save(&path)
                    .unwrap();
            } else {
                img.save(&path).unwrap();
            }
            states += &format!("{x}\n");
            if t + 1 < FRAMES {
                let u = if (t / 3 + e) % 2 == 0 { 1.5 } else { -1.5 };
                controls += &format!("{u},{}\n", (t % 2) as f64 * 0.5);
                x = (x + u).clamp(3.0, 44.0);
            }
        }
        std::fs::write(ep.join("controls.csv"), controls).unwrap();
        std::fs::write(ep.join("states.csv"), states).unwrap();
    }
}

fn options(from: &Path, out: &Path) -> ImportOptions {
    ImportOptions {
        from: from.to_path_buf(),
        out: out.to_path_buf(),
        preprocess: Preprocess {
            threshold: 1.0,
            crop: CropBand {
                top: 0.0,
                bottom: 1.0,
                left: 0.0,
                right: 1.0,
            },
            height: 16,
            width: 16,
        },
        test_share: 0.2,
        val_share: 0.2,
        seed: 3,
        dt: None,
        name: None,
        stack: 2,
        overwrite: false,
        progress: false,
    }
}

#[test]
fn an_imported_system_trains_serves_and_plans() {
    let rec = tempfile::tempdir().unwrap();
    write_recording(rec.path());
    let out = tempfile::tempdir().unwrap();
    let data = out.path().join("slider");
    let summary = import(&options(rec.path(), &data)).unwrap();
    assert_eq!(summary.episodes.iter().sum::<usize>(), EPISODES);
    assert!(
        summary.episodes.iter().all(|&n| n >= 1),
        "{:?}",
        summary.episodes
    );
    assert_eq!(summary.frames, EPISODES * FRAMES);
    assert_eq!(summary.system.name, "slider");
    assert_eq!(summary.system.bounds(), (vec![-2.0, 0.0], vec![2.0, 1.0]));
    assert_eq!(summary.system.states, vec!["position"]);

    // The splits read back with the recorded values, and the same import writes the same bytes.
    let train = Dataset::open_split(&data, Split::Train).unwrap();
    assert_eq!(train.meta.control_dim, 2);
    assert_eq!(train.meta.dt, 0.05);
    assert_eq!(train.frame_size(), (16, 16));
    assert_eq!(train.episode_len(0), FRAMES);
    let c = train.control(0, 0);
    assert!(c[0].abs() == 1.5 && c[1] == 0.0, "{c:?}");
    let again = out.path().join("again");
    import(&options(rec.path(), &again)).unwrap();
    for split in Split::ALL {
        assert_eq!(
            std::fs::read(split.file_in(&data)).unwrap(),
            std::fs::read(split.file_in(&again)).unwrap()
        );
    }
    // The dark square is dark in the frames, the background light.
    let frame = train.frame(0, 0);
    assert!(frame.iter().any(|&p| p < 60) && frame.iter().any(|&p| p > 200));

    // A tiny model trains on it (its two controls from the data); its checkpoint describes the system.
    let run = common::tiny_run(&data, 4);
    let ckpt_path = run.path().join("checkpoint.safetensors");
    let bin = env!("CARGO_BIN_EXE_cknet");
    let run_cli = |args: &[&str]| {
        let out = std::process::Command::new(bin).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };
    let ckpt = ckpt_path.to_str().unwrap();
    let data_arg = data.to_str().unwrap();
    run_cli(&[
        "readout",
        "--model",
        ckpt,
        "--data",
        data_arg,
        "--output",
        "position",
        "--output",
        "far=abs(position - 24) / 20",
        "--rollout-steps",
        "2",
        "--quadratic",
    ]);
    run_cli(&[
        "task",
        "--model",
        ckpt,
        "--target",
        "30,0",
        "--q",
        "1,0",
        "--r",
        "0.1",
        "--horizon",
        "6",
        "--planner",
        "cem",
        "--no-terminal-cost",
        "--candidates",
        "16",
        "--init-std",
        "1.0",
    ]);
    let model = std::sync::Arc::new(cknet::infer::Inference::load(&ckpt_path).unwrap());
    let system = model.config.model.system.clone().unwrap();
    assert_eq!(system.name, "slider");
    assert_eq!(model.control_bounds(), (vec![-2.0, 0.0], vec![2.0, 1.0]));
    let readout = model.readout.clone().unwrap();
    assert_eq!(readout.names, vec!["position", "far"]);
    assert_eq!(readout.formula(1), "abs(position - 24) / 20");
    assert!(readout.fitted_on.ends_with("rollouts of 1..=2 steps"));
    assert!(readout.is_quadratic());

    // Served: ModelInfo shows the system and the task; a Plan with no goal plans the model's task
    // within the system's bounds.
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        use cknet::serve::pb;
        let server = common::start_model(model.clone(), Default::default()).await;
        let mut client = server.client().await;
        let info = client
            .get_model_info(pb::GetModelInfoRequest::default())
            .await
            .unwrap()
            .into_inner();
        assert_eq!(info.env, "slider");
        let sys = info.system.unwrap();
        assert_eq!(sys.controls.len(), 2);
        assert_eq!(
            (sys.controls[1].name.as_str(), sys.controls[1].high),
            ("spin", 1.0)
        );
        let served = info.readout.unwrap();
        let l = model.latent() as u32;
        assert_eq!(
            served.quadratic.unwrap().q.unwrap().shape,
            vec![2, l * (l + 1) / 2]
        );
        let task = info.default_task.unwrap();
        assert_eq!(task.horizon, 6);
        assert_eq!(task.method, pb::PlanMethod::Cem as i32);
        assert!(!task.terminal_cost);
        assert_eq!(
            (task.candidates, task.iterations, task.init_std),
            (16, 3, 1.0)
        );
        assert_eq!(task.goal.unwrap().target, vec![30.0, 0.0]);
        let frames: Vec<f32> = (0..2).flat_map(|t| train.frame_unit(0, t)).collect();
        let reply = client
            .plan(pb::PlanRequest {
                start: Some(pb::plan_request::Start::Frames(pb::Frames {
                    source: Some(pb::frames::Source::Tensor(cknet::wire::tensor(
                        &[1, 2, 16, 16],
                        &frames,
                    ))),
                })),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let controls = reply.controls.unwrap();
        assert_eq!(controls.shape, vec![6, 2]);
        let values: Vec<f32> = controls
            .data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        for row in values.chunks_exact(2) {
            assert!(
                (-2.0..=2.0).contains(&row[0]) && (0.0..=1.0).contains(&row[1]),
                "{row:?}"
            );
        }
        assert_eq!(reply.readouts.unwrap().shape, vec![7, 2]);
    });
}

/// Imports a broken copy of the recording and returns the error text; nothing may be written.
fn refused(break_it: impl FnOnce(&Path)) -> String {
    let rec = tempfile::tempdir().unwrap();
    write_recording(rec.path());
    break_it(rec.path());
    let out = tempfile::tempdir().unwrap();
    let data = out.path().join("d");
    let err = import(&options(rec.path(), &data)).unwrap_err().to_string();
    assert!(!data.exists(), "{err}: the dataset folder was written");
    assert_eq!(
        std::fs::read_dir(out.path()).unwrap().count(),
        0,
        "{err}: something was left beside it"
    );
    err
}

fn rewrite(path: &Path, f: impl FnOnce(String) -> String) {
    let text = std::fs::read_to_string(path).unwrap();
    std::fs::write(path, f(text)).unwrap();
}

/// A change that spoils a good recording, and the parts its error must name.
type BadCase<'a> = (Box<dyn FnOnce(&Path) + 'a>, &'a [&'a str]);

#[test]
fn bad_recordings_are_refused_naming_the_file_and_row() {
    let ep = |d: &Path| d.join("ep02");
    let cases: Vec<BadCase> = vec![
        (
            Box::new(|d| rewrite(&ep(d).join("controls.csv"), |t| t + "1,0\n")),
            &["ep02/controls.csv", "14 rows", "need 13"],
        ),
        (
            Box::new(|d| {
                rewrite(&ep(d).join("controls.csv"), |t| {
                    t.replacen("0.5\n", "NaN\n", 1)
                })
            }),
            &["ep02/controls.csv", "row ", "not finite"],
        ),
        (
            Box::new(|d| {
                rewrite(&ep(d).join("controls.csv"), |t| {
                    t.replacen("1.5,", "2.5,", 1)
                })
            }),
            &[
                "ep02/controls.csv",
                "row 0 (line 2)",
                "push = 2.5",
                "outside",
            ],
        ),
        (
            Box::new(|d| {
                rewrite(&ep(d).join("controls.csv"), |t| {
                    t.replacen("push,spin", "push", 1)
                })
            }),
            &["ep02/controls.csv", "line 2", "2 values", "header names 1"],
        ),
        (
            Box::new(|d| {
                rewrite(&ep(d).join("controls.csv"), |t| {
                    t.replacen("push,spin", "push,twist", 1)
                })
            }),
            &["ep02/controls.csv", "push,twist", "push,spin"],
        ),
        (
            Box::new(|d| std::fs::remove_file(ep(d).join("controls.csv")).unwrap()),
            &["ep02/controls.csv", "missing"],
        ),
        (
            Box::new(|d| std::fs::remove_file(ep(d).join("states.csv")).unwrap()),
            &["ep02/states.csv", "missing"],
        ),
        (
            Box::new(|d| rewrite(&ep(d).join("states.csv"), |t| t + "3\n")),
            &["ep02/states.csv", "15 rows", "14 frames"],
        ),
        (
            Box::new(|d| {
                image::RgbImage::new(40, 32)
                    .save(ep(d).join("000005.png"))
                    .unwrap()
            }),
            &["ep02/000005.png", "frame 5 is 40x32", "48x32"],
        ),
        (
            Box::new(|d| {
                std::fs::write(ep(d).join("000007.png"), b"\x89PNG\r\n\x1a\nbroken").unwrap()
            }),
            &["ep02/000007.png", "unreadable image"],
        ),
        (
            Box::new(|d| std::fs::remove_file(ep(d).join("000004.png")).unwrap()),
            &["ep02", "frame 4 is missing"],
        ),
        (
            Box::new(|d| {
                let short = d.join("ep99");
                std::fs::create_dir_all(&short).unwrap();
                for t in 0..2 {
                    image::RgbImage::new(48, 32)
                        .save(short.join(format!("{t:06}.png")))
                        .unwrap();
                }
                std::fs::write(short.join("controls.csv"), "push,spin\n0,0\n").unwrap();
            }),
            &["ep99", "2 frames", "at least 3"],
        ),
        (
            Box::new(|d| rewrite(&d.join("meta.json"), |t| t.replace("\"dt\": 0.05,", ""))),
            &["meta.json", "no frame period", "--dt"],
        ),
        (
            Box::new(|d| {
                rewrite(&d.join("meta.json"), |t| {
                    t.replace("\"high\": 1", "\"high\": -1")
                })
            }),
            &["meta.json", "system.controls[1]", "not a finite interval"],
        ),
    ];
    for (break_it, parts) in cases {
        let err = refused(break_it);
        for part in parts {
            assert!(err.contains(part), "'{part}' not in: {err}");
        }
    }
}

#[test]
fn numpy_controls_and_an_unreadable_frame_found_late_leave_nothing() {
    // controls.npy instead of controls.csv: the same dataset.
    let rec = tempfile::tempdir().unwrap();
    write_recording(rec.path());
    let out = tempfile::tempdir().unwrap();
    import(&options(rec.path(), &out.path().join("csv"))).unwrap();
    for e in 0..EPISODES {
        let ep = rec.path().join(format!("ep{e:02}"));
        let text = std::fs::read_to_string(ep.join("controls.csv")).unwrap();
        let values: Vec<f32> = text
            .lines()
            .skip(1)
            .flat_map(|l| {
                l.split(',')
                    .map(|v| v.parse::<f32>().unwrap())
                    .collect::<Vec<_>>()
            })
            .collect();
        let header = format!(
            "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, 2), }}",
            values.len() / 2
        );
        let mut header = header.into_bytes();
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(b' ');
        }
        header.push(b'\n');
        let mut npy = b"\x93NUMPY\x01\x00".to_vec();
        npy.extend((header.len() as u16).to_le_bytes());
        npy.extend(header);
        npy.extend(values.iter().flat_map(|v| v.to_le_bytes()));
        std::fs::write(ep.join("controls.npy"), npy).unwrap();
        std::fs::remove_file(ep.join("controls.csv")).unwrap();
    }
    import(&options(rec.path(), &out.path().join("npy"))).unwrap();
    for split in Split::ALL {
        let a = Dataset::open_split(&out.path().join("csv"), split).unwrap();
        let b = Dataset::open_split(&out.path().join("npy"), split).unwrap();
        for e in 0..a.episodes() {
            for t in 0..a.episode_len(e) - 1 {
                assert_eq!(a.control(e, t), b.control(e, t));
            }
        }
    }
    // A frame whose header reads but whose pixels do not is found while writing: nothing stays.
    let png = std::fs::read(rec.path().join("ep04/000003.png")).unwrap();
    std::fs::write(rec.path().join("ep04/000003.png"), &png[..png.len() / 2]).unwrap();
    let err = import(&options(rec.path(), &out.path().join("late")))
        .unwrap_err()
        .to_string();
    assert!(err.contains("ep04/000003.png"), "{err}");
    assert!(!out.path().join("late").exists());
    let left: Vec<_> = std::fs::read_dir(out.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(left.len(), 2, "{left:?}");
    // An existing dataset is not overwritten without --overwrite.
    let err = import(&options(rec.path(), &out.path().join("csv")))
        .unwrap_err()
        .to_string();
    assert!(err.contains("--overwrite"), "{err}");
}

#[test]
fn the_command_line_takes_the_split_as_two_comma_separated_shares() {
    let rec = tempfile::tempdir().unwrap();
    write_recording(rec.path());
    let out = tempfile::tempdir().unwrap();
    let run = |split: &str, name: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
            .args([
                "import", "--quiet", "--size", "16x16", "--split", split, "--from",
            ])
            .arg(rec.path())
            .arg("--out")
            .arg(out.path().join(name))
            .output()
            .unwrap()
    };
    let done = run("0.34,0.17", "ok");
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let stdout = String::from_utf8_lossy(&done.stdout);
    assert!(
        stdout.contains("6 episodes (test 2, val 1, train 3)"),
        "{stdout}"
    );
    let done = run("0.5", "one");
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(
        !done.status.success() && stderr.contains("--split takes two shares"),
        "{stderr}"
    );
    assert!(!out.path().join("one").exists());
}
