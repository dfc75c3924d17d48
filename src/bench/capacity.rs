//! `cknet bench capacity`: what one core of a daemon serves, the figure a fleet is sized by.
//!
//! The command starts `cknet serve` as a child process pinned to the first `daemon_cores` CPUs
//! (`--workers` that many), drives it from the remaining CPUs with a closed loop of clients per
//! case, and divides the calls each case completed by the CPU time the daemon spent on them (its
//! utime + stime from `/proc`). Pinning keeps the clients' own work off the daemon's core, and the
//! CPU time makes the figure honest when the daemon is not quite saturated.
//!
//! The frames are the model's own simulator's (a seeded run under random controls), so that a
//! planner sees the states it would see in control; a model of a system without a simulator gets
//! mid-grey frames.

use super::{percentile, rss_mib};
use anyhow::{bail, Context, Result};
use cknet::infer::Inference;
use cknet::model::RequestedPrecision;
use cknet::wire::pb::{self, cknet_client::CknetClient};
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::transport::Channel;

pub struct Options {
    pub model: PathBuf,
    pub seconds: f64,
    pub clients: usize,
    pub daemon_cores: usize,
    pub precision: RequestedPrecision,
    pub only: Option<String>,
}

/// One kind of call a controller makes, timed on its own.
#[derive(Clone, Copy)]
enum Case {
    /// Encode of one stacked state, u8 pixels.
    Encode,
    /// Predict from a latent, latents only.
    Predict { candidates: usize, horizon: usize },
    /// Plan from one stacked state (u8 pixels), the model's task, this planner.
    Plan(pb::PlanMethod),
    /// One step of a Control stream: a preprocessed frame in, an action out.
    Control,
}

impl Case {
    fn name(self) -> String {
        match self {
            Case::Encode => "Encode".into(),
            Case::Predict {
                candidates,
                horizon,
            } => format!("Predict K={candidates} h={horizon}"),
            Case::Plan(m) => format!(
                "Plan {}",
                m.as_str_name().trim_start_matches("PLAN_METHOD_")
            ),
            Case::Control => "Control step".into(),
        }
    }
}

const CASES: [Case; 7] = [
    Case::Encode,
    Case::Predict {
        candidates: 1,
        horizon: 120,
    },
    Case::Predict {
        candidates: 64,
        horizon: 120,
    },
    Case::Plan(pb::PlanMethod::Lqr),
    Case::Plan(pb::PlanMethod::Mpc),
    Case::Plan(pb::PlanMethod::Cem),
    Case::Control,
];

/// A controller ticking at this rate makes one call per tick: the fleet line's unit.
const CONTROL_HZ: f64 = 50.0;
/// The share of a core a daemon is sized to keep busy, so that queueing does not eat the tick.
const TARGET_BUSY: f64 = 0.7;

/// What a case measured.
struct Measured {
    calls: usize,
    wall: f64,
    daemon_cpu: f64,
    /// Sorted latencies, ms.
    latencies: Vec<f64>,
    /// Control steps answered stale or calls shed: not counted as calls.
    refused: usize,
}

/// The precomputed inputs: stacked states and single preprocessed frames, u8.
struct Inputs {
    shape: [usize; 3],
    states: Vec<Vec<u8>>,
    frames: Vec<Vec<u8>>,
    /// The Predict cases' requests, by candidate count ([`super::rpc::predict_request`]).
    predicts: Vec<((usize, usize), pb::PredictRequest)>,
    /// For LQR and MPC where the model's own task is not quadratic (MountainCar's energy cost):
    /// its target with unit weights on every read-out, so that they have a task of their shape.
    quadratic: Option<(pb::Goal, Vec<f64>, f64, usize)>,
}

pub fn capacity(options: Options) -> Result<()> {
    let model = Inference::load(&options.model)
        .with_context(|| format!("loading {}", options.model.display()))?;
    let inputs = Arc::new(inputs(&model)?);
    let cpus = allowed_cpus()?;
    let pinned = cpus.len() > options.daemon_cores;
    let (daemon_cpus, client_cpus) = if pinned {
        cpus.split_at(options.daemon_cores)
    } else {
        eprintln!(
            "only {} CPU(s) allowed: the daemon and the clients share them, so the figures \
             count the clients' work too",
            cpus.len()
        );
        (&cpus[..], &cpus[..])
    };
    let daemon = Daemon::start(&options, daemon_cpus)?;
    set_affinity(0, client_cpus)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(client_cpus.len().max(1))
        .enable_all()
        .build()?;
    println!(
        "bench capacity: model {} ({}), daemon on CPU {:?} (--workers {}, --precision {}), \
         {} clients per case on CPU {:?}, {:.0} s per case after 1 s of warm-up",
        model.config.name,
        options.model.display(),
        daemon_cpus,
        daemon_cpus.len(),
        options.precision,
        options.clients,
        client_cpus,
        options.seconds
    );
    println!(
        "  {:<20} {:>9} {:>10} {:>12} {:>8} {:>8} {:>12}",
        "case", "calls/s", "daemon CPU", "calls/core·s", "p50 ms", "p99 ms", "ctrl/core"
    );
    if inputs.quadratic.is_some() {
        println!(
            "  (the model's task is not quadratic: LQR and MPC regulate to its target with unit \
             weights on every read-out)"
        );
    }
    let only = options.only.as_deref().unwrap_or("");
    let mut failed = Vec::new();
    for case in CASES.into_iter().filter(|c| c.name().contains(only)) {
        let result = rt.block_on(async {
            let channel = cknet::client::connect(format!("http://{}", daemon.addr)).await?;
            run_case(case, &channel, &inputs, options.clients, 1.0, &daemon).await?;
            run_case(
                case,
                &channel,
                &inputs,
                options.clients,
                options.seconds,
                &daemon,
            )
            .await
        });
        match result {
            Ok(m) => print_case(case, &m),
            Err(e) => {
                println!("  {:<20} failed: {e:#}", case.name());
                failed.push(case.name());
            }
        }
    }
    println!(
        "  calls/core·s: calls per second of the daemon's CPU time; ctrl/core: controllers at \
         {CONTROL_HZ:.0} Hz, one such call per tick, that one core serves kept {:.0} % busy",
        TARGET_BUSY * 100.0
    );
    println!(
        "  the daemon's peak resident memory: {:.0} MiB",
        rss_mib(&daemon.child.id().to_string()).1
    );
    daemon.stop()?;
    anyhow::ensure!(
        failed.is_empty(),
        "cases that failed: {}",
        failed.join(", ")
    );
    Ok(())
}

fn print_case(case: Case, m: &Measured) {
    let per_core = m.calls as f64 / m.daemon_cpu.max(1e-9);
    println!(
        "  {:<20} {:>9.0} {:>9.0} % {:>12.0} {:>8.2} {:>8.2} {:>12.1}{}",
        case.name(),
        m.calls as f64 / m.wall,
        100.0 * m.daemon_cpu / m.wall,
        per_core,
        percentile(&m.latencies, 0.5),
        percentile(&m.latencies, 0.99),
        per_core * TARGET_BUSY / CONTROL_HZ,
        if m.refused > 0 {
            format!("  ({} shed or stale, not counted)", m.refused)
        } else {
            String::new()
        }
    );
}

/// The frames of a seeded run of the model's simulator under random controls (mid-grey frames
/// where the model's system has none), preprocessed as the model's preprocessing says.
fn inputs(model: &Inference) -> Result<Inputs> {
    let m = &model.config.model;
    let shape = [m.stack, m.height, m.width];
    let frame_len = m.height * m.width;
    let env = m.system.as_ref().and_then(|s| s.builtin_kind());
    let frames: Vec<Vec<u8>> = match (env, m.preprocess.as_ref()) {
        (Some(env), Some(pre)) => {
            let mut rng = rand::rngs::StdRng::seed_from_u64(7);
            let mut sim = env.reset(&mut rng);
            (0..200)
                .map(|_| {
                    let plane = pre.apply(&sim.render());
                    sim.step(rng.random_range(-1.0..1.0));
                    plane
                })
                .collect()
        }
        _ => vec![vec![128u8; frame_len]],
    };
    if frames[0].len() != frame_len {
        bail!(
            "the preprocessed frame has {} pixels, the model takes {frame_len}",
            frames[0].len()
        );
    }
    let states = (0..frames.len())
        .map(|t| {
            (0..m.stack)
                .flat_map(|j| {
                    frames[(t + frames.len() - j) % frames.len()]
                        .iter()
                        .copied()
                })
                .collect()
        })
        .collect();
    let quadratic = model.default_task().and_then(|task| {
        let g = &task.goal;
        (!g.linear.is_empty() || g.q.iter().any(|&w| w < 0.0)).then(|| {
            let goal = pb::Goal {
                target: g.target.clone(),
                cost: String::new(),
                linear: vec![],
            };
            (goal, vec![1.0; g.q.len()], g.r, task.horizon)
        })
    });
    Ok(Inputs {
        shape,
        states,
        frames,
        predicts: CASES
            .iter()
            .filter_map(|c| match *c {
                Case::Predict {
                    candidates,
                    horizon,
                } => Some((
                    (candidates, horizon),
                    super::rpc::predict_request(model, candidates, horizon, false),
                )),
                _ => None,
            })
            .collect(),
        quadratic,
    })
}

fn u8_tensor(shape: &[usize], data: &[u8]) -> pb::Tensor {
    pb::Tensor {
        shape: shape.iter().map(|&d| d as u32).collect(),
        dtype: pb::Dtype::U8 as i32,
        data: data.to_vec().into(),
        values: vec![],
    }
}

fn frames(shape: &[usize], data: &[u8]) -> pb::Frames {
    pb::Frames {
        source: Some(pb::frames::Source::Tensor(u8_tensor(shape, data))),
    }
}

/// The model's own task, planned by `method` (LQR and MPC: [`Inputs::quadratic`] where set).
fn plan_request(inputs: &Inputs, method: pb::PlanMethod) -> pb::PlanRequest {
    let mut request = pb::PlanRequest {
        method: method as i32,
        ..Default::default()
    };
    if let (pb::PlanMethod::Lqr | pb::PlanMethod::Mpc, Some((goal, q, r, horizon))) =
        (method, &inputs.quadratic)
    {
        request.goal = Some(goal.clone());
        request.q.clone_from(q);
        request.r = *r;
        request.horizon = *horizon as u32;
    }
    request
}

/// `clients` closed loops of `case` for `seconds`.
async fn run_case(
    case: Case,
    channel: &Channel,
    inputs: &Arc<Inputs>,
    clients: usize,
    seconds: f64,
    daemon: &Daemon,
) -> Result<Measured> {
    let cpu0 = daemon.cpu_seconds()?;
    let t0 = Instant::now();
    let deadline = t0 + Duration::from_secs_f64(seconds);
    let tasks: Vec<_> = (0..clients)
        .map(|i| {
            let client = CknetClient::new(channel.clone());
            let inputs = inputs.clone();
            tokio::spawn(async move {
                match case {
                    Case::Control => control_loop(client, &inputs, i, deadline).await,
                    _ => unary_loop(case, client, &inputs, i, deadline).await,
                }
            })
        })
        .collect();
    let (mut latencies, mut refused) = (Vec::new(), 0);
    for task in tasks {
        let (l, r) = task.await??;
        latencies.extend(l);
        refused += r;
    }
    let wall = t0.elapsed().as_secs_f64();
    let daemon_cpu = daemon.cpu_seconds()? - cpu0;
    latencies.sort_by(f64::total_cmp);
    Ok(Measured {
        calls: latencies.len(),
        wall,
        daemon_cpu,
        latencies,
        refused,
    })
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// One client's unary calls until `deadline`: latencies (ms) and the calls shed.
async fn unary_loop(
    case: Case,
    mut client: CknetClient<Channel>,
    inputs: &Inputs,
    first: usize,
    deadline: Instant,
) -> Result<(Vec<f64>, usize)> {
    let (mut latencies, mut shed) = (Vec::new(), 0);
    let mut k = first * 37;
    while Instant::now() < deadline {
        k += 1;
        let state = &inputs.states[k % inputs.states.len()];
        let t = Instant::now();
        let result = match case {
            Case::Encode => client
                .encode(pb::EncodeRequest {
                    frames: Some(frames(&inputs.shape, state)),
                    ..Default::default()
                })
                .await
                .map(drop),
            Case::Predict {
                candidates,
                horizon,
            } => client
                .predict(
                    inputs
                        .predicts
                        .iter()
                        .find(|(key, _)| *key == (candidates, horizon))
                        .map(|(_, r)| r.clone())
                        .expect("a request for every Predict case"),
                )
                .await
                .map(drop),
            Case::Plan(method) => {
                let mut request = plan_request(inputs, method);
                let mut shape = vec![1];
                shape.extend(inputs.shape);
                request.start = Some(pb::plan_request::Start::Frames(frames(&shape, state)));
                request.seed = k as u64;
                client.plan(request).await.map(drop)
            }
            Case::Control => unreachable!("Control runs as a stream"),
        };
        match result {
            Ok(()) => latencies.push(ms_since(t)),
            Err(s) if s.code() == tonic::Code::ResourceExhausted => {
                shed += 1;
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            Err(s) => bail!("{}: {:?}: {}", case.name(), s.code(), s.message()),
        }
    }
    Ok((latencies, shed))
}

/// One client's Control stream until `deadline`: the latency of each step, and the stale steps.
async fn control_loop(
    mut client: CknetClient<Channel>,
    inputs: &Inputs,
    first: usize,
    deadline: Instant,
) -> Result<(Vec<f64>, usize)> {
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    tx.send(pb::Observation {
        setup: Some(plan_request(inputs, pb::PlanMethod::Unspecified)),
        frame: None,
    })
    .await?;
    let mut actions = client
        .control(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .map_err(|s| anyhow::anyhow!("Control: {:?}: {}", s.code(), s.message()))?
        .into_inner();
    let [_, h, w] = inputs.shape;
    let (mut latencies, mut stale) = (Vec::new(), 0);
    let mut k = first * 37;
    while Instant::now() < deadline {
        k += 1;
        let t = Instant::now();
        tx.send(pb::Observation {
            setup: None,
            frame: Some(frames(&[1, h, w], &inputs.frames[k % inputs.frames.len()])),
        })
        .await?;
        let action = actions
            .message()
            .await
            .map_err(|s| anyhow::anyhow!("Control: {:?}: {}", s.code(), s.message()))?
            .context("the daemon ended the Control stream")?;
        if action.stale {
            stale += 1;
        } else {
            latencies.push(ms_since(t));
        }
    }
    Ok((latencies, stale))
}

/// The CPUs this process may run on.
fn allowed_cpus() -> Result<Vec<usize>> {
    // SAFETY: `set` is a plain bit set that sched_getaffinity fills in; its size is passed.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::sched_getaffinity(0, std::mem::size_of_val(&set), &mut set) };
    if rc != 0 {
        bail!("sched_getaffinity: {}", std::io::Error::last_os_error());
    }
    Ok((0..libc::CPU_SETSIZE as usize)
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect())
}

/// Pins thread `tid` (0: the calling one; threads it starts later inherit it) to `cpus`.
fn set_affinity(tid: libc::pid_t, cpus: &[usize]) -> std::io::Result<()> {
    // SAFETY: as in `allowed_cpus`.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in cpus {
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    if unsafe { libc::sched_setaffinity(tid, std::mem::size_of_val(&set), &set) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// The `cknet serve` child process under measurement.
struct Daemon {
    child: Child,
    addr: std::net::SocketAddr,
    log: PathBuf,
}

impl Daemon {
    fn start(options: &Options, cpus: &[usize]) -> Result<Daemon> {
        // A free port: bound, read and released (the daemon binds it a moment later).
        let addr = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?;
        let log =
            std::env::temp_dir().join(format!("cknet-bench-capacity-{}.log", std::process::id()));
        let mut command = Command::new(std::env::current_exe()?);
        command
            .arg("serve")
            .arg("--model")
            .arg(&options.model)
            .args(["--addr", &addr.to_string()])
            .args(["--workers", &cpus.len().to_string()])
            .args(["--precision", &options.precision.to_string()])
            // candle and rayon size their pools from this, not from the affinity mask.
            .env("RAYON_NUM_THREADS", cpus.len().to_string())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log)?);
        let cpus = cpus.to_vec();
        // SAFETY: sched_setaffinity and prctl are async-signal-safe; nothing else runs between
        // fork and exec.
        unsafe {
            std::os::unix::process::CommandExt::pre_exec(&mut command, move || {
                // The daemon goes when this command does, even on Ctrl-C (no Drop runs then).
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                set_affinity(0, &cpus)
            });
        }
        let child = command.spawn().context("starting `cknet serve`")?;
        let mut daemon = Daemon { child, addr, log };
        daemon.wait_ready()?;
        Ok(daemon)
    }

    fn wait_ready(&mut self) -> Result<()> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let until = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(status) = self.child.try_wait()? {
                bail!("`cknet serve` exited ({status}): {}", self.log_tail());
            }
            let health = rt.block_on(cknet::client::check_health(
                self.addr,
                "",
                Duration::from_secs(1),
                None,
            ));
            // 1: SERVING.
            if matches!(health, Ok(1)) {
                return Ok(());
            }
            if Instant::now() > until {
                bail!(
                    "`cknet serve` did not answer its health check in 60 s: {}",
                    self.log_tail()
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(5)..].join("\n")
    }

    /// The daemon's CPU time so far (user + system), from /proc/PID/stat.
    fn cpu_seconds(&self) -> Result<f64> {
        let path = format!("/proc/{}/stat", self.child.id());
        let stat = std::fs::read_to_string(&path).with_context(|| format!("reading {path}"))?;
        // Fields after the command name, which is in parentheses and may hold spaces.
        let fields: Vec<&str> = stat
            .rsplit_once(')')
            .map(|(_, rest)| rest.split_whitespace().collect())
            .unwrap_or_default();
        let ticks = |i: usize| -> Result<f64> {
            fields
                .get(i)
                .and_then(|v| v.parse::<f64>().ok())
                .with_context(|| format!("{path}: no field {}", i + 3))
        };
        // utime and stime are the 14th and 15th fields; the state, the 3rd, is fields[0].
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        Ok((ticks(11)? + ticks(12)?) / hz)
    }

    fn stop(mut self) -> Result<()> {
        // SIGTERM: the daemon drains and exits on its own.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let status = self.child.wait()?;
        let _ = std::fs::remove_file(&self.log);
        anyhow::ensure!(status.success(), "`cknet serve` exited with {status}");
        Ok(())
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
