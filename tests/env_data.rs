//! Simulators, renderer, collection and the dataset format.

use cknet::data::{collect, dataset, CollectOptions, Dataset, Split};
use cknet::env::{cartpole::CartPole, mountaincar::MountainCar, EnvKind, Simulator};

/// Gymnasium CartPole-v1's discrete step, evaluated with its own formulas in CPython (f64), from
/// [0.01, -0.02, 0.03, 0.04] under actions 1,0,0,1,1,1,0,1,0,0 (action 1 = +force, 0 = -force).
const GYM_CARTPOLE: [[f64; 4]; 10] = [
    [
        0.009600000000000001,
        0.17467919574755525,
        0.030799999999999998,
        -0.2430687179600081,
    ],
    [
        0.013093583914951107,
        -0.020868848948191993,
        0.025938625640799837,
        0.0591679999394166,
    ],
    [
        0.012676206935987267,
        -0.21635292104612766,
        0.02712198563958817,
        0.3599205713784138,
    ],
    [
        0.008349148515064714,
        -0.021626799199488206,
        0.03432039706715644,
        0.0759116989474441,
    ],
    [
        0.00791661253107495,
        0.17298676004769037,
        0.035838631046105324,
        -0.20574851582677406,
    ],
    [
        0.011376347732028757,
        0.3675783725675468,
        0.03172366072956984,
        -0.4869142013445082,
    ],
    [
        0.01872791518337969,
        0.17202349486382784,
        0.02198537670267968,
        -0.18440428392099584,
    ],
    [
        0.022168385080656248,
        0.36682408600495897,
        0.01829729102425976,
        -0.4700713747851109,
    ],
    [
        0.02950486680075543,
        0.1714485132472654,
        0.008895863528557544,
        -0.17167796834313398,
    ],
    [
        0.03293383706570074,
        -0.02379962460232901,
        0.0054623041616948635,
        0.12379799946559022,
    ],
];

#[test]
fn cartpole_with_unit_controls_matches_gymnasium_bit_for_bit() {
    let mut sim = CartPole::new([0.01, -0.02, 0.03, 0.04]);
    let actions = [1, 0, 0, 1, 1, 1, 0, 1, 0, 0];
    for (a, want) in actions.iter().zip(GYM_CARTPOLE) {
        let out = sim.step(if *a == 1 { 1.0 } else { -1.0 });
        assert_eq!(sim.state, want);
        assert!(!out.terminated);
        assert_eq!(out.reward, 1.0);
    }
}

#[test]
fn cartpole_clamps_force_and_terminates_past_the_angle_limit() {
    let mut big = CartPole::new([0.0; 4]);
    let mut unit = CartPole::new([0.0; 4]);
    big.step(7.0);
    unit.step(1.0);
    assert_eq!(big.state, unit.state);
    let mut falling = CartPole::new([0.0, 0.0, 0.25, 0.0]);
    let first = falling.step(0.0);
    assert!(first.terminated);
    assert_eq!(first.reward, 1.0);
    assert_eq!(falling.step(0.0).reward, 0.0);
}

#[test]
fn mountaincar_matches_gymnasium_f32_trajectory() {
    // Expected values from Gymnasium's formulas in CPython with the state rounded to f32 each step.
    let mut sim = MountainCar::new(-0.5, 0.0);
    for _ in 0..5 {
        for u in [1.0, 1.0, -0.5, 0.3] {
            sim.step(u);
        }
    }
    assert!((sim.position as f64 - (-0.41261810064315796)).abs() < 1e-6);
    assert!((sim.velocity as f64 - 0.004944026470184326).abs() < 1e-6);
}

#[test]
fn mountaincar_left_wall_is_inelastic_and_goal_pays_100() {
    let mut sim = MountainCar::new(-1.19, -0.07);
    sim.step(-1.0);
    assert_eq!(sim.position as f64, -1.2f32 as f64);
    assert_eq!(sim.velocity, 0.0);
    let mut sim = MountainCar::new(0.44, 0.07);
    let out = sim.step(0.5);
    assert!(out.terminated);
    assert!((out.reward - (100.0 - 0.025)).abs() < 1e-9);
    let out = MountainCar::new(0.0, 0.0).step(-1.0);
    assert!((out.reward + 0.1).abs() < 1e-7);
}

#[test]
fn cartpole_render_has_a_black_cart_on_white() {
    let frame = CartPole::new([0.0; 4]).render();
    assert_eq!((frame.width(), frame.height()), (600, 400));
    // Cart centre: x = 300, y = 100 in Gymnasium's y-up coordinates, row 299 after the flip.
    assert_eq!(frame.get_pixel(300, 400 - 1 - 95).0, [0, 0, 0]);
    assert_eq!(frame.get_pixel(10, 10).0, [255, 255, 255]);
    // The pole (brown) above the cart, the track line black across the frame.
    assert_eq!(frame.get_pixel(300, 400 - 1 - 180).0, [202, 152, 101]);
    assert_eq!(frame.get_pixel(20, 400 - 1 - 100).0, [0, 0, 0]);
}

#[test]
fn mountaincar_render_places_the_car_on_the_curve() {
    let pos = -0.5;
    let frame = MountainCar::new(pos, 0.0).render();
    let scale = 600.0 / 1.8;
    let x = ((pos + 1.2) * scale) as u32;
    let y = (10.0 + 10.0 + cknet::env::mountaincar::height(pos) * scale) as u32;
    assert_eq!(frame.get_pixel(x, 399 - y).0, [0, 0, 0]);
    assert_eq!(frame.get_pixel(300, 5).0, [255, 255, 255]);
}

#[test]
fn preprocessed_cart_is_dark_and_background_white() {
    let p = EnvKind::CartPole.default_preprocess();
    let img = p.apply(&CartPole::new([0.0; 4]).render());
    assert_eq!(img.len(), p.height * p.width);
    let dark = img.iter().filter(|&&v| v < 64).count();
    assert!(dark >= 6, "cart should leave dark pixels, found {dark}");
    assert!(img.iter().filter(|&&v| v == 255).count() > img.len() * 8 / 10);
}

fn tiny_collect(dir: &std::path::Path, env: EnvKind, seed: u64) -> CollectOptions {
    let mut p = env.default_preprocess();
    p.height = 12;
    p.width = 24;
    CollectOptions {
        env,
        out: dir.to_path_buf(),
        episodes: Some(5),
        seed,
        preprocess: p,
        steps: Some((20, 30)),
        holds: None,
        pairs: None,
        start: None,
        progress: false,
    }
}

#[test]
fn collection_is_deterministic_and_round_trips() {
    for env in [EnvKind::CartPole, EnvKind::MountainCar] {
        let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        collect(&tiny_collect(a.path(), env, 7)).unwrap();
        collect(&tiny_collect(b.path(), env, 7)).unwrap();
        for split in Split::ALL {
            let (x, y) = (
                std::fs::read(split.file_in(a.path())).unwrap(),
                std::fs::read(split.file_in(b.path())).unwrap(),
            );
            assert!(x == y, "{env} {split:?} differs between identical runs");
        }
        let train = Dataset::open_split(a.path(), Split::Train).unwrap();
        assert_eq!(train.meta.system, cknet::system::SystemSpec::builtin(env));
        assert_eq!(train.frame_size(), (12, 24));
        let total: usize = (0..train.episodes()).map(|e| train.episode_len(e)).sum();
        assert_eq!(total, train.meta.frames);
        // Each episode's states replay under its controls in the simulator.
        let e = 0;
        let mut sim = env.simulator(train.state(e, 0)).unwrap();
        for t in 0..train.episode_len(e) - 1 {
            sim.step(train.control(e, t)[0] as f64);
            let (got, want) = (sim.state(), train.state(e, t + 1));
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() < 1e-12, "{env} step {t}: {got:?} vs {want:?}");
            }
        }
    }
    let c = tempfile::tempdir().unwrap();
    collect(&tiny_collect(c.path(), EnvKind::CartPole, 8)).unwrap();
    let a = tempfile::tempdir().unwrap();
    collect(&tiny_collect(a.path(), EnvKind::CartPole, 7)).unwrap();
    assert_ne!(
        std::fs::read(Split::Train.file_in(a.path())).unwrap(),
        std::fs::read(Split::Train.file_in(c.path())).unwrap(),
        "a different seed gives different data"
    );
}

#[test]
fn collection_starts_where_start_says_and_records_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = tiny_collect(dir.path(), EnvKind::CartPole, 7);
    let spec = "theta=0.15|-0.15,theta_dot=-0.3:0.3";
    opts.start = Some(spec.parse().unwrap());
    collect(&opts).unwrap();
    for split in Split::ALL {
        let data = Dataset::open_split(dir.path(), split).unwrap();
        assert_eq!(data.meta.start.as_deref(), Some(spec));
        assert!(
            data.meta.dataset_id.ends_with("-start"),
            "{}",
            data.meta.dataset_id
        );
        for e in 0..data.episodes() {
            let s = data.state(e, 0);
            assert!(
                (s[2].abs() - 0.15).abs() < 1e-9 && s[3].abs() <= 0.3,
                "{split:?} {e}: {s:?}"
            );
        }
    }
    // A name the system does not have is refused before anything is written.
    let bad = tempfile::tempdir().unwrap();
    let mut opts = tiny_collect(&bad.path().join("out"), EnvKind::CartPole, 7);
    opts.start = Some("angle=0.1".parse().unwrap());
    let err = collect(&opts).unwrap_err().to_string();
    assert!(
        err.contains("start: cartpole has no state component 'angle'"),
        "{err}"
    );
    assert!(!bad.path().join("out").exists());
}

/// Share of the split's controls that lie in runs of at least `min` equal ±1 values.
fn held_share(data: &Dataset, min: usize) -> f64 {
    let (mut held, mut total) = (0, 0);
    for e in 0..data.episodes() {
        let u: Vec<f32> = (0..data.episode_len(e) - 1)
            .map(|t| data.control(e, t)[0])
            .collect();
        total += u.len();
        let mut t = 0;
        while t < u.len() {
            let run = u[t..].iter().take_while(|&&v| v == u[t]).count();
            if u[t].abs() == 1.0 && run >= min {
                held += run;
            }
            t += run;
        }
    }
    held as f64 / total as f64
}

#[test]
fn held_segments_are_recorded_and_make_long_runs_of_full_push() {
    let (plain, held) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut opts = tiny_collect(plain.path(), EnvKind::MountainCar, 3);
    opts.steps = Some((150, 200));
    collect(&opts).unwrap();
    let spec = cknet::data::collect::HoldSegments {
        share: 0.5,
        min_steps: 10,
        max_steps: 12,
    };
    opts.out = held.path().to_path_buf();
    opts.holds = Some(spec);
    collect(&opts).unwrap();
    let (plain, held) = (
        Dataset::open_split(plain.path(), Split::Train).unwrap(),
        Dataset::open_split(held.path(), Split::Train).unwrap(),
    );
    assert_eq!(plain.meta.holds, None);
    assert_eq!(held.meta.holds, Some(spec));
    assert!(
        held.meta.dataset_id.contains("hold"),
        "{}",
        held.meta.dataset_id
    );
    assert_ne!(plain.meta.dataset_id, held.meta.dataset_id);
    let (p, h) = (held_share(&plain, 10), held_share(&held, 10));
    assert!(p < 0.1, "controller alone holds {p:.2} of steps");
    assert!((0.3..0.7).contains(&h), "held share {h:.2}, asked 0.5");
    let bad = cknet::data::collect::HoldSegments { share: 1.0, ..spec };
    opts.holds = Some(bad);
    let err = collect(&opts).unwrap_err().to_string();
    assert!(err.contains("--hold-share"), "{err}");
}

#[test]
fn windows_hold_the_right_frames_and_controls() {
    let dir = tempfile::tempdir().unwrap();
    let (h, w, n) = (2, 3, 1);
    // Frame t of episode e has every pixel equal to 10·e + t; control t equals t + 0.5.
    let episodes: Vec<dataset::EpisodeData> = (0..2)
        .map(|e| dataset::EpisodeData {
            frames: (0..6u8).flat_map(|t| vec![10 * e + t; h * w]).collect(),
            controls: (0..5).map(|t| t as f32 + 0.5).collect(),
            states: (0..6).flat_map(|t| [t as f64, e as f64]).collect(),
        })
        .collect();
    let mut pre = EnvKind::CartPole.default_preprocess();
    pre.height = h;
    pre.width = w;
    let meta = dataset::DatasetMeta {
        format_version: dataset::FORMAT_VERSION,
        dataset_id: "synthetic".into(),
        system: cknet::system::SystemSpec {
            controls: (0..n)
                .map(|i| cknet::system::ControlSpec {
                    name: format!("u{i}"),
                    low: -1.0,
                    high: 1.0,
                })
                .collect(),
            ..cknet::system::SystemSpec::builtin(EnvKind::CartPole)
        },
        split: Split::Train,
        seed: 0,
        preprocess: pre,
        control_dim: n,
        state_dim: 2,
        episodes: 2,
        frames: 12,
        dt: 0.02,
        controller: "test".into(),
        holds: None,
        pairs: None,
        start: None,
    };
    dataset::write_split(dir.path(), &meta, &episodes).unwrap();
    let ds = Dataset::open_split(dir.path(), Split::Train).unwrap();
    // steps = 3, stack = 2: 5 frames per window, 6 frames per episode → 2 starts per episode.
    let starts = ds.window_starts(3, 2);
    assert_eq!(starts, vec![(0, 0), (0, 1), (1, 0), (1, 1)]);
    let mut frames = vec![0f32; 5 * h * w];
    let mut controls = vec![0f32; 3];
    ds.fill_window((1, 1), 3, 2, &mut frames, &mut controls);
    let firsts: Vec<f32> = frames.chunks(h * w).map(|f| f[0] * 255.0).collect();
    assert_eq!(firsts, vec![11.0, 12.0, 13.0, 14.0, 15.0]);
    // x_0 = frames 1,2; the control moving it to x_1 is applied after frame 2: control index 2.
    assert_eq!(controls, vec![2.5, 3.5, 4.5]);
    assert_eq!(ds.state(1, 3), &[3.0, 1.0]);
}

#[test]
fn truncated_or_foreign_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    collect(&tiny_collect(dir.path(), EnvKind::MountainCar, 1)).unwrap();
    let path = Split::Val.file_in(dir.path());
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let err = Dataset::open(&path).unwrap_err().to_string();
    assert!(err.contains("not a cknet dataset"), "{err}");
    std::fs::write(&path, b"hello, I am not a dataset").unwrap();
    assert!(Dataset::open(&path)
        .unwrap_err()
        .to_string()
        .contains("not a cknet dataset"));
    let missing = Dataset::open(&dir.path().join("nope.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(missing.contains("nope.safetensors"), "{missing}");
}

#[test]
fn bad_collect_options_leave_no_files() {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = tiny_collect(dir.path(), EnvKind::CartPole, 0);
    opts.episodes = Some(2);
    assert!(collect(&opts).is_err());
    opts.episodes = Some(5);
    opts.steps = Some((10, 5));
    assert!(collect(&opts).is_err());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    assert!(EnvKind::CartPole.simulator(&[0.0, 1.0]).is_err());
    assert!(EnvKind::MountainCar.simulator(&[f64::NAN, 0.0]).is_err());
}

#[test]
fn paired_branches_share_their_start_and_differ_by_the_push() {
    let (plain, paired) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut opts = tiny_collect(plain.path(), EnvKind::MountainCar, 3);
    collect(&opts).unwrap();
    let spec = cknet::data::collect::PairBranches {
        count: 3,
        steps: 12,
        min_hold: 5,
        max_hold: 8,
        prefix: 4,
    };
    opts.out = paired.path().to_path_buf();
    opts.pairs = Some(spec);
    collect(&opts).unwrap();
    // The ordinary episodes are the same with or without pairs, in every split.
    let open = |dir: &std::path::Path, split| Dataset::open_split(dir, split).unwrap();
    for split in Split::ALL {
        let (a, b) = (open(plain.path(), split), open(paired.path(), split));
        let added = if split == Split::Train {
            2 * spec.count
        } else {
            0
        };
        assert_eq!(b.episodes(), a.episodes() + added, "{split:?}");
        assert_eq!(
            b.meta.pairs,
            (added > 0).then_some(spec),
            "pairs live in train only"
        );
        for e in 0..a.episodes() {
            assert_eq!(a.episode_len(e), b.episode_len(e));
            for t in 0..a.episode_len(e) {
                assert_eq!(
                    a.frame(e, t),
                    b.frame(e, t),
                    "{split:?} episode {e} frame {t}"
                );
                assert_eq!(a.state(e, t), b.state(e, t));
            }
        }
    }
    let b = open(paired.path(), Split::Train);
    assert!(
        b.meta.dataset_id.contains("-pairs3x12"),
        "{}",
        b.meta.dataset_id
    );
    for k in 0..spec.count {
        let (plus, minus) = spec.episodes_of(b.episodes(), k);
        let len = b.episode_len(plus);
        assert_eq!(len, spec.prefix + spec.steps, "a car never ends its branch");
        assert_eq!(len, b.episode_len(minus));
        for t in 0..spec.prefix {
            assert_eq!(b.frame(plus, t), b.frame(minus, t), "pair {k} frame {t}");
            assert_eq!(b.state(plus, t), b.state(minus, t));
        }
        for t in 0..spec.prefix - 1 {
            assert_eq!(b.control(plus, t), b.control(minus, t));
        }
        // The pushes: +1 and -1 for the same number of steps, at least min_hold.
        let pushed = |e: usize, sign: f32| {
            (spec.prefix - 1..len - 1)
                .take_while(|&t| b.control(e, t)[0] == sign)
                .count()
        };
        let hold = pushed(plus, 1.0);
        assert!(
            (spec.min_hold..=spec.steps).contains(&hold),
            "pair {k}: {hold}"
        );
        assert!(pushed(minus, -1.0) >= spec.min_hold);
        // Opposite pushes leave the car faster to the right in the plus branch.
        let v = |e: usize| b.state(e, spec.prefix - 1 + spec.min_hold)[1];
        assert!(v(plus) > v(minus), "pair {k}: {} vs {}", v(plus), v(minus));
        // Each branch replays in the simulator from the shared state.
        let mut sim = EnvKind::MountainCar
            .simulator(b.state(minus, spec.prefix - 1))
            .unwrap();
        for t in spec.prefix - 1..len - 1 {
            sim.step(b.control(minus, t)[0] as f64);
            assert_eq!(sim.state(), b.state(minus, t + 1));
        }
    }
    opts.pairs = Some(cknet::data::collect::PairBranches {
        max_hold: 13,
        ..spec
    });
    let err = collect(&opts).unwrap_err().to_string();
    assert!(err.contains("--pair-hold"), "{err}");
}
