//! Clients of the daemon. [`RemoteController`] plans through a running `cknet serve`: it preprocesses
//! its camera frames itself (the same code the daemon would run) and sends the stacked state with each
//! Plan call, the previous plan as warm start.

use crate::control::episode::{Action, Controller, FrameStack, StepTiming};
use crate::control::{Error, Method, Result, Task};
use crate::wire::pb::{self, cknet_client::CknetClient};
use std::time::Instant;
use tonic::transport::Channel;

/// What the daemon's model looks like, from GetModelInfo.
#[derive(Debug, Clone)]
pub struct RemoteModel {
    pub name: String,
    pub env: String,
    pub controls: usize,
    pub readout_names: Vec<String>,
    /// What each output was fitted to (empty: the state columns of those names).
    pub readout_formulas: Vec<String>,
    /// The planner of the model's own task, if it has one.
    pub planner: Option<crate::goal::PlannerKind>,
}

/// What a controller asks the daemon to plan for. The default (everything `None`) is the served
/// model's own task, with its planner and horizon.
#[derive(Debug, Clone, Default)]
pub struct TaskRequest {
    /// A goal of one's own instead of the model's task.
    pub goal: Option<crate::goal::Goal>,
    /// Weights on the model task's read-outs instead of its own (with no goal).
    pub q: Option<Vec<f64>>,
    pub r: Option<f64>,
    pub horizon: Option<usize>,
    /// How to plan [default: the task's planner].
    pub method: Option<Method>,
    /// Bounds of every control component [default: the model's].
    pub bounds: Option<(f64, f64)>,
}

impl TaskRequest {
    /// Exactly `task`, planned by `method`.
    pub fn of(task: &Task, method: Method) -> Self {
        let uniform = |v: &[f64]| v.iter().all(|x| *x == v[0]).then(|| v[0]);
        Self {
            goal: Some(task.goal.clone()),
            horizon: Some(task.horizon),
            method: Some(method),
            bounds: uniform(&task.u_min).zip(uniform(&task.u_max)),
            ..Default::default()
        }
    }
}

pub struct RemoteController {
    runtime: tokio::runtime::Runtime,
    client: CknetClient<Channel>,
    stack: FrameStack,
    input: [usize; 3],
    request: pb::PlanRequest,
    /// The previous plan shifted by one step, sent back as the next call's warm start.
    warm: Option<Vec<f32>>,
    step: u64,
    pub model: RemoteModel,
}

/// Largest HTTP/2 DATA frame this client accepts (the protocol's default is 16 KiB): a 1 MB Predict
/// reply of 64 candidates' latents then comes in one frame instead of 64, which shortens such a
/// call's p50 (docs/NOTES.md, "Kernel choices").
pub const MAX_FRAME_BYTES: u32 = 1 << 20;

/// A loopback-friendly endpoint for `url`: no Nagle delay, large frames.
pub fn endpoint(
    url: String,
) -> std::result::Result<tonic::transport::Endpoint, tonic::transport::Error> {
    Ok(tonic::transport::Endpoint::from_shared(url)?
        .tcp_nodelay(true)
        .max_frame_size(MAX_FRAME_BYTES))
}

/// A channel to `url` (`http://host:port`) whose socket sends each call's HEADERS and DATA in one
/// write ([`crate::gather`]); tonic's own connector sends them in two, and the daemon wakes for each.
pub async fn connect(url: String) -> std::result::Result<Channel, tonic::transport::Error> {
    endpoint(url)?
        .connect_with_connector(GatheringConnector)
        .await
}

/// How often a `dns:///` channel resolves its name again ([`connect_dns`]).
pub const RESOLVE_EVERY: std::time::Duration = std::time::Duration::from_secs(30);

/// A channel over every address `authority` (`host:port`) resolves to, what `dns:///host:port`
/// names: a Kubernetes headless Service's pods. Each call goes to one of them (tower's balancer,
/// which picks the less loaded of two), and the name is resolved again every [`RESOLVE_EVERY`] so
/// that pods which come and go join and leave; a failed or empty lookup keeps the last addresses.
pub async fn connect_dns(authority: &str) -> std::io::Result<Channel> {
    let authority = authority.to_string();
    connect_resolved(
        move || {
            let authority = authority.clone();
            async move { Ok(tokio::net::lookup_host(authority).await?.collect()) }
        },
        RESOLVE_EVERY,
    )
    .await
}

/// [`connect_dns`] with the lookup `resolve`, asked again every `every`.
pub async fn connect_resolved<R, F>(
    resolve: R,
    every: std::time::Duration,
) -> std::io::Result<Channel>
where
    R: Fn() -> F + Send + 'static,
    F: std::future::Future<Output = std::io::Result<Vec<std::net::SocketAddr>>> + Send,
{
    use std::collections::BTreeSet;
    use tonic::transport::channel::Change;
    let first: BTreeSet<_> = resolve().await?.into_iter().collect();
    if first.is_empty() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::NotFound,
            "the name resolves to no address",
        ));
    }
    let (channel, changes) = Channel::balance_channel(first.len().max(16));
    let endpoint_of = |addr: std::net::SocketAddr| {
        endpoint(format!("http://{addr}")).expect("a socket address makes a valid URL")
    };
    for &addr in &first {
        let _ = changes.send(Change::Insert(addr, endpoint_of(addr))).await;
    }
    tokio::spawn(async move {
        let mut known = first;
        loop {
            tokio::select! {
                () = tokio::time::sleep(every) => {}
                // The channel and its clones are gone: nothing to keep up to date.
                () = changes.closed() => return,
            }
            let now: BTreeSet<_> = match resolve().await {
                Ok(addrs) if !addrs.is_empty() => addrs.into_iter().collect(),
                _ => continue,
            };
            let inserts = now
                .difference(&known)
                .map(|&a| Change::Insert(a, endpoint_of(a)));
            let removes = known.difference(&now).map(|&a| Change::Remove(a));
            for change in inserts.chain(removes).collect::<Vec<_>>() {
                if changes.send(change).await.is_err() {
                    return;
                }
            }
            known = now;
        }
    });
    Ok(channel)
}

/// Opens TCP connections for tonic as [`crate::gather::Gathering`] sockets, without Nagle's delay.
#[derive(Clone, Copy)]
struct GatheringConnector;

impl tower_service::Service<http::Uri> for GatheringConnector {
    type Response = hyper_util::rt::TokioIo<crate::gather::Gathering<tokio::net::TcpStream>>;
    type Error = std::io::Error;
    type Future = std::pin::Pin<
        Box<dyn std::future::Future<Output = std::io::Result<Self::Response>> + Send>,
    >;

    fn poll_ready(
        &mut self,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::task::Poll::Ready(Ok(()))
    }

    fn call(&mut self, uri: http::Uri) -> Self::Future {
        Box::pin(async move {
            let invalid = |why: String| std::io::Error::new(std::io::ErrorKind::InvalidInput, why);
            if uri.scheme_str() != Some("http") {
                return Err(invalid(format!(
                    "{uri}: this client speaks plaintext gRPC only (http://host:port)"
                )));
            }
            let host = uri
                .host()
                .ok_or_else(|| invalid(format!("no host in {uri}")))?;
            // An IPv6 literal comes bracketed in a URI; the socket address wants it bare.
            let host = host.trim_start_matches('[').trim_end_matches(']');
            let port = uri.port_u16().unwrap_or(80);
            let stream = tokio::net::TcpStream::connect((host, port)).await?;
            stream.set_nodelay(true)?;
            // Every flush waits once: the request's HEADERS are flushed before its body is sent.
            Ok(hyper_util::rt::TokioIo::new(crate::gather::Gathering::new(
                stream, 0,
            )))
        })
    }
}

fn transport(e: impl std::fmt::Display) -> Error {
    Error::Planner(format!("daemon: {e}"))
}

/// A required tensor of the daemon's answer, validated.
fn reply_tensor(t: Option<&pb::Tensor>, name: &str) -> Result<crate::wire::Dense> {
    let t = t.ok_or_else(|| transport(format!("the answer has no {name}")))?;
    crate::wire::dense(t, name).map_err(transport)
}

impl RemoteController {
    /// Connects to `addr` (host:port, plaintext; `dns:///host:port` for every address the name
    /// resolves to, [`connect_dns`]) and prepares Plan requests for `task` on the served model
    /// `model` (`""`: the daemon's default).
    pub fn connect(addr: &str, model: &str, task: &TaskRequest) -> Result<Self> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(transport)?;
        let url = if addr.contains("://") {
            addr.to_string()
        } else {
            format!("http://{addr}")
        };
        let (client, info) = runtime.block_on(async {
            let channel = match url.strip_prefix("dns:///") {
                Some(authority) => connect_dns(authority).await.map_err(transport)?,
                None => connect(url).await.map_err(transport)?,
            };
            let mut client = CknetClient::new(channel);
            let info = client
                .get_model_info(pb::GetModelInfoRequest {
                    model: model.to_string(),
                })
                .await
                .map_err(transport)?
                .into_inner();
            Ok::<_, Error>((client, info))
        })?;
        let pre = info
            .preprocessing
            .ok_or_else(|| transport("the served model records no image preprocessing"))?;
        let preprocess = crate::env::Preprocess {
            threshold: pre.threshold,
            crop: crate::env::CropBand {
                top: pre.crop_top,
                bottom: pre.crop_bottom,
                left: pre.crop_left,
                right: pre.crop_right,
            },
            height: pre.height as usize,
            width: pre.width as usize,
        };
        let [c, h, w] = info.input_shape[..] else {
            return Err(transport("input_shape is not [c, H, W]"));
        };
        let (method, candidates, iterations, seed) = match task.method {
            None => (pb::PlanMethod::Unspecified, 0, 0, 0),
            Some(Method::Lqr) => (pb::PlanMethod::Lqr, 0, 0, 0),
            Some(Method::Mpc) => (pb::PlanMethod::Mpc, 0, 0, 0),
            Some(Method::Cem(s)) => (
                pb::PlanMethod::Cem,
                s.candidates as u32,
                s.iterations as u32,
                s.seed,
            ),
        };
        let (goal, q, r) = match &task.goal {
            Some(g) => (Some(crate::wire::goal(g)), g.q.clone(), g.r),
            None => (
                None,
                task.q.clone().unwrap_or_default(),
                task.r.unwrap_or(0.0),
            ),
        };
        let request = pb::PlanRequest {
            start: None,
            goal,
            q,
            r,
            u_min: task.bounds.map(|b| b.0),
            u_max: task.bounds.map(|b| b.1),
            horizon: task.horizon.unwrap_or(0) as u32,
            method: method as i32,
            candidates,
            iterations,
            seed,
            warm_start: None,
            model: model.to_string(),
            terminal_cost: None,
            init_std: None,
            reencode_every: 0,
        };
        Ok(Self {
            runtime,
            client,
            stack: FrameStack::new(preprocess, c as usize),
            input: [c as usize, h as usize, w as usize],
            request,
            warm: None,
            step: 0,
            model: RemoteModel {
                name: info.name,
                env: info.env,
                controls: info.control_dim as usize,
                readout_names: info
                    .readout
                    .as_ref()
                    .map(|r| r.names.clone())
                    .unwrap_or_default(),
                readout_formulas: info.readout.map(|r| r.formulas).unwrap_or_default(),
                planner: info
                    .default_task
                    .and_then(|t| pb::PlanMethod::try_from(t.method).ok())
                    .and_then(crate::wire::planner_kind),
            },
        })
    }
}

impl Controller for RemoteController {
    fn reset(&mut self) -> Result<()> {
        self.stack.clear();
        self.warm = None;
        Ok(())
    }

    fn act(&mut self, frame: &image::RgbImage) -> Result<Action> {
        let t0 = Instant::now();
        let state = self.stack.push(frame);
        // The preprocessed pixels are whole bytes: u8 on the wire is exact and 4x smaller than f32.
        let bytes: Vec<u8> = state.iter().map(|&v| (v * 255.0).round() as u8).collect();
        let [c, h, w] = self.input;
        let mut request = self.request.clone();
        request.start = Some(pb::plan_request::Start::Frames(pb::Frames {
            source: Some(pb::frames::Source::Tensor(pb::Tensor {
                shape: vec![1, c as u32, h as u32, w as u32],
                dtype: pb::Dtype::U8 as i32,
                data: bytes.into(),
                values: vec![],
            })),
        }));
        let n = self.model.controls;
        // The previous plan goes back as the warm start (LQR and MPC ignore it); each step a new
        // CEM draw, as the in-process planner's RNG advances.
        request.warm_start = self
            .warm
            .as_ref()
            .map(|w| crate::wire::tensor(&[w.len() / n, n], w));
        request.seed = self.request.seed.wrapping_add(self.step);
        self.step += 1;
        let t1 = Instant::now();
        let reply = self
            .runtime
            .block_on(self.client.plan(request))
            .map_err(|s| transport(format!("{:?}: {}", s.code(), s.message())))?
            .into_inner();
        let t2 = Instant::now();
        let controls = reply_tensor(reply.controls.as_ref(), "controls")?;
        let readouts = reply_tensor(reply.readouts.as_ref(), "readouts")?;
        let m = readouts.shape.get(1).copied().unwrap_or(0);
        let u = &controls.values;
        self.warm = Some(u[n..].iter().chain(&u[u.len() - n..]).copied().collect());
        Ok(Action {
            u: controls.values[..self.model.controls]
                .iter()
                .map(|&v| v as f64)
                .collect(),
            readout: readouts.values[..m].iter().map(|&v| v as f64).collect(),
            timing: StepTiming {
                preprocess_ms: (t1 - t0).as_secs_f64() * 1e3,
                rpc_ms: (t2 - t1).as_secs_f64() * 1e3,
                ..Default::default()
            },
        })
    }
}

/// A controller that holds one Control session per episode: the setup once, then only the newest
/// preprocessed frame per step; the daemon keeps the frame stack and the warm plan.
pub struct SessionController {
    runtime: tokio::runtime::Runtime,
    client: CknetClient<Channel>,
    preprocess: crate::env::Preprocess,
    setup: pb::PlanRequest,
    session: Option<(
        tokio::sync::mpsc::Sender<pb::Observation>,
        tonic::Streaming<pb::Action>,
    )>,
    /// The last planned read-out, which a stale action (the daemon had no capacity) repeats.
    last_readout: Vec<f64>,
    /// Actions the daemon answered stale on this stream.
    pub stale_actions: u64,
    /// Sessions opened again after a busy daemon's retry delay (RESOURCE_EXHAUSTED with a
    /// `RetryInfo`), over the controller's life.
    pub busy_retries: u64,
    /// Busy refusals in a row waited out before opening fails ([`BUSY_RETRIES`]).
    pub busy_retry_limit: usize,
    pub model: RemoteModel,
}

/// How many busy refusals in a row a [`SessionController`] waits out before it gives up, as the
/// Python client's `ControlSession(busy_retries=5)`.
pub const BUSY_RETRIES: usize = 5;

/// The delay a busy daemon asks for: RESOURCE_EXHAUSTED with a `google.rpc.RetryInfo`; `None` for
/// any other status.
pub fn retry_delay(status: &tonic::Status) -> Option<std::time::Duration> {
    use tonic_types::StatusExt;
    if status.code() != tonic::Code::ResourceExhausted {
        return None;
    }
    status.get_details_retry_info()?.retry_delay
}

impl SessionController {
    pub fn connect(addr: &str, model: &str, task: &TaskRequest) -> Result<Self> {
        let plan = RemoteController::connect(addr, model, task)?;
        Ok(Self {
            preprocess: plan.stack.preprocess(),
            setup: plan.request,
            model: plan.model,
            runtime: plan.runtime,
            client: plan.client,
            session: None,
            last_readout: Vec::new(),
            stale_actions: 0,
            busy_retries: 0,
            busy_retry_limit: BUSY_RETRIES,
        })
    }

    /// Opens a Control stream and sends the setup; a busy refusal is waited out
    /// `busy_retry_limit` times in a row, each after the delay the daemon asks for.
    fn open(
        &mut self,
    ) -> Result<(
        tokio::sync::mpsc::Sender<pb::Observation>,
        tonic::Streaming<pb::Action>,
    )> {
        let mut busy = 0;
        loop {
            let (tx, rx) = tokio::sync::mpsc::channel(4);
            tx.try_send(pb::Observation {
                setup: Some(self.setup.clone()),
                frame: None,
            })
            .map_err(transport)?;
            let opened = self.runtime.block_on(
                self.client
                    .control(tokio_stream::wrappers::ReceiverStream::new(rx)),
            );
            match opened {
                Ok(actions) => return Ok((tx, actions.into_inner())),
                Err(status) => match retry_delay(&status) {
                    Some(delay) if busy < self.busy_retry_limit => {
                        busy += 1;
                        self.busy_retries += 1;
                        std::thread::sleep(delay);
                    }
                    _ => {
                        return Err(transport(format!(
                            "{:?}: {}",
                            status.code(),
                            status.message()
                        )))
                    }
                },
            }
        }
    }
}

impl Controller for SessionController {
    fn reset(&mut self) -> Result<()> {
        self.session = None;
        self.session = Some(self.open()?);
        self.last_readout.clear();
        Ok(())
    }

    fn act(&mut self, frame: &image::RgbImage) -> Result<Action> {
        let t0 = Instant::now();
        let plane = self.preprocess.apply(frame);
        let (h, w) = (self.preprocess.height as u32, self.preprocess.width as u32);
        let t1 = Instant::now();
        let (tx, actions) = self
            .session
            .as_mut()
            .ok_or_else(|| transport("no session; reset first"))?;
        tx.try_send(pb::Observation {
            setup: None,
            frame: Some(pb::Frames {
                source: Some(pb::frames::Source::Tensor(pb::Tensor {
                    shape: vec![1, h, w],
                    dtype: pb::Dtype::U8 as i32,
                    data: plane.into(),
                    values: vec![],
                })),
            }),
        })
        .map_err(transport)?;
        let action = self
            .runtime
            .block_on(actions.message())
            .map_err(|s| transport(format!("{:?}: {}", s.code(), s.message())))?
            .ok_or_else(|| transport("the daemon closed the session"))?;
        let t2 = Instant::now();
        let control = reply_tensor(action.control.as_ref(), "control")?;
        if action.stale {
            self.stale_actions += 1;
        } else {
            let readouts = reply_tensor(action.readouts.as_ref(), "readouts")?;
            let m = readouts.shape.get(1).copied().unwrap_or(0);
            self.last_readout = readouts.values[..m].iter().map(|&v| v as f64).collect();
        }
        Ok(Action {
            u: control.values.iter().map(|&v| v as f64).collect(),
            readout: self.last_readout.clone(),
            timing: StepTiming {
                preprocess_ms: (t1 - t0).as_secs_f64() * 1e3,
                rpc_ms: (t2 - t1).as_secs_f64() * 1e3,
                ..Default::default()
            },
        })
    }
}

/// Why a health check gave no status.
#[derive(Debug, thiserror::Error)]
pub enum HealthError {
    #[error("connecting to {addr}: {source}")]
    Connect {
        addr: std::net::SocketAddr,
        source: tonic::transport::Error,
    },
    #[error("health check of '{service}': {}", source.message())]
    Check {
        service: String,
        source: tonic::Status,
    },
}

/// The grpc.health.v1 status of `service` at `addr` (plain text, or TLS trusting `tls` = (PEM,
/// domain)), what `cknet health` asks.
pub async fn check_health(
    addr: std::net::SocketAddr,
    service: &str,
    timeout: std::time::Duration,
    tls: Option<(Vec<u8>, String)>,
) -> std::result::Result<i32, HealthError> {
    use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
    let connect = |source| HealthError::Connect { addr, source };
    let scheme = if tls.is_some() { "https" } else { "http" };
    let mut endpoint = Endpoint::from_shared(format!("{scheme}://{addr}"))
        .map_err(connect)?
        .connect_timeout(timeout)
        .timeout(timeout);
    if let Some((pem, domain)) = tls {
        endpoint = endpoint
            .tls_config(
                ClientTlsConfig::new()
                    .ca_certificate(Certificate::from_pem(pem))
                    .domain_name(domain),
            )
            .map_err(connect)?;
    }
    let channel = endpoint.connect().await.map_err(connect)?;
    let reply = tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest {
            service: service.to_string(),
        })
        .await
        .map_err(|source| HealthError::Check {
            service: service.to_string(),
            source,
        })?;
    Ok(reply.into_inner().status)
}
