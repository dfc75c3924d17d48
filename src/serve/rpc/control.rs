//! Control: a stream of frames in, a control per frame out, the task set once by the first message.
//! The session's frame stack, warm plan and step live here, in this daemon's memory.

use super::plan::plan_into_wire;
use crate::control::episode::PlaneStack;
use crate::control::Planner;
use crate::infer::Inference;
use crate::serve::command;
use crate::serve::engine::{CancelToken, Pool};
use crate::serve::error::{Result, ServeError};
use crate::serve::images::DecodeLimits;
use crate::serve::limits::Limits;
use crate::serve::metrics::Metrics;
use crate::serve::repository::Repository;
use crate::serve::states::{self, States};
use crate::wire::{self, pb};
use std::sync::Arc;
use tonic::Status;

/// What a Control session needs from the service; its model is the one its setup names, for the
/// whole session.
pub struct ControlSession {
    pub models: Arc<Repository>,
    pub pool: Arc<Pool>,
    pub decode: Arc<DecodeLimits>,
    pub limits: Limits,
    pub metrics: Arc<Metrics>,
    /// True once the daemon drains.
    pub draining: tokio::sync::watch::Receiver<bool>,
}

/// The state a Control session carries from frame to frame, shared with the one pool job at a time
/// that works on it, so that a job the pool sheds loses nothing.
struct SessionState {
    planner: Planner,
    planes: PlaneStack,
    /// Frames answered so far.
    step: u64,
    /// Frames received and not yet in the stack (a shed job leaves its frame here); only the newest
    /// `c` can matter.
    backlog: std::collections::VecDeque<States>,
    /// The last plan's controls `[h, n]` and how many of its steps were answered since: what a shed
    /// frame is answered with.
    last_plan: Option<(Vec<f32>, usize)>,
}

impl SessionState {
    fn new(planner: Planner, depth: usize) -> Self {
        Self {
            planner,
            planes: PlaneStack::new(depth),
            step: 0,
            backlog: Default::default(),
            last_plan: None,
        }
    }

    fn receive(&mut self, frame: States) {
        if self.backlog.len() == self.planes.depth() {
            self.backlog.pop_front();
        }
        self.backlog.push_back(frame);
    }

    /// The answer to a frame the pool had no room for: the previous plan's next control, or `None`
    /// before any plan.
    fn stale_action(&mut self, n: usize) -> Option<Answer> {
        let (controls, used) = self.last_plan.as_mut()?;
        let steps = controls.len() / n;
        let i = (*used).min(steps - 1);
        *used += 1;
        let answer = Answer {
            step: self.step,
            control: controls[i * n..(i + 1) * n].to_vec(),
            plan: None,
        };
        self.planner.applied(&answer.control);
        self.step += 1;
        Some(answer)
    }
}

/// What a frame is answered with: the control to apply now and the plan it comes from (`None` for a
/// stale answer, the last plan's next control).
struct Answer {
    step: u64,
    control: Vec<f32>,
    plan: Option<crate::control::Plan>,
}

impl Answer {
    fn into_wire(self, horizon: usize) -> pb::Action {
        let n = self.control.len();
        let control = Some(wire::tensor_owned(&[n], self.control));
        match self.plan {
            Some(plan) => pb::Action {
                step: self.step,
                control,
                readouts: Some(plan_into_wire(&plan, horizon, n).1),
                cost: plan.cost,
                stale: false,
            },
            None => pb::Action {
                step: self.step,
                control,
                readouts: None,
                cost: f64::NAN,
                stale: true,
            },
        }
    }
}

impl ControlSession {
    /// The next message, `None` when the client closed its side; a quiet client is an error, and
    /// so is the daemon's drain (`UNAVAILABLE`, telling the client how to go on elsewhere).
    async fn next(
        &self,
        inbound: &mut tonic::Streaming<pb::Observation>,
        draining: &mut tokio::sync::watch::Receiver<bool>,
    ) -> Result<Option<pb::Observation>> {
        let message = tokio::time::timeout(self.limits.control_idle, inbound.message());
        let message = tokio::select! {
            biased;
            // A dropped sender is a daemon gone as well.
            _ = draining.wait_for(|d| *d) => return Err(ServeError::Draining(DRAINING.into())),
            message = message => message,
        };
        match message {
            Err(_) => Err(ServeError::DeadlineExceeded(format!(
                "{:.1} s without a message; the Control session is closed",
                self.limits.control_idle.as_secs_f64()
            ))),
            Ok(Err(status)) => Err(ServeError::invalid("observation", status.message())),
            Ok(Ok(message)) => Ok(message),
        }
    }

    /// Runs the session until the client closes it; returns the frames answered.
    pub async fn run(
        &self,
        mut inbound: tonic::Streaming<pb::Observation>,
        tx: &tokio::sync::mpsc::Sender<std::result::Result<pb::Action, Status>>,
    ) -> Result<u64> {
        let mut draining = self.draining.clone();
        let Some(first) = self.next(&mut inbound, &mut draining).await? else {
            return Ok(0);
        };
        let setup = first
            .setup
            .as_ref()
            .ok_or_else(|| ServeError::invalid("setup", "the first message sets the task"))?;
        let served = self.models.get(&setup.model)?;
        if served.model.readout.is_none() {
            return Err(crate::control::Error::NoReadout.into());
        }
        let (task, method, warm) = command::plan_task(setup, &served.model, &self.limits)?;
        let horizon = task.horizon;
        let (model, regulators) = (served.model.clone(), served.regulators.clone());
        let depth = served.shape.input.stack;
        // Solving the LQR problem takes up to ~100 ms: on the pool, like every computation.
        let state = self
            .pool
            .run(None, move |_| {
                let mut planner = Planner::with_cache(model, task, method, Some(&regulators))?;
                if let Some(w) = warm {
                    planner.warm_start(&w)?;
                }
                Ok(SessionState::new(planner, depth))
            })
            .await?;
        let state = Arc::new(std::sync::Mutex::new(state));
        let mut pending = first.frame.is_some().then_some(first);
        loop {
            let obs = match pending.take() {
                Some(obs) => obs,
                None => match self.next(&mut inbound, &mut draining).await? {
                    Some(obs) => obs,
                    None => return Ok(lock_session(&state)?.step),
                },
            };
            let frame = states::control_frame(&obs, &served.shape)?;
            let lane = frame.lane();
            lock_session(&state)?.receive(frame);
            let (model, decode, shared) =
                (served.model.clone(), self.decode.clone(), state.clone());
            let answer = match self
                .pool
                .run_in(lane, None, move |token| {
                    control_step(&model, &decode, &mut *lock_session(&shared)?, token)
                })
                .await
            {
                Ok(answer) => answer,
                Err(busy @ ServeError::ResourceExhausted { .. }) => {
                    let answer = lock_session(&state)?
                        .stale_action(served.model.controls())
                        .ok_or(busy)?;
                    self.metrics.shed_frame("Control");
                    answer
                }
                Err(e) => return Err(e),
            };
            super::send_or_end(tx, answer.into_wire(horizon), "its actions").await?;
        }
    }
}

/// What a Control stream ends with when the daemon drains: the session lives in this daemon's
/// memory, so the client goes on with a new stream (a balancer sends it to another replica) that
/// carries the same setup and the last c frames, whose first action is a fresh session's on them.
const DRAINING: &str = "this daemon is shutting down: reconnect and send the setup and your last \
                        c frames again (the frame stack); the session goes on from there";

/// The session's state; no job holds the lock when the runtime takes it (at most one runs per
/// session, and it is awaited).
fn lock_session(
    state: &std::sync::Mutex<SessionState>,
) -> Result<std::sync::MutexGuard<'_, SessionState>> {
    state
        .lock()
        .map_err(|_| ServeError::Internal("a Control step panicked".into()))
}

/// One frame of a Control session: preprocess the frames received since the last step into the
/// stack, encode, plan.
fn control_step(
    model: &Inference,
    decode: &DecodeLimits,
    session: &mut SessionState,
    token: &CancelToken,
) -> Result<Answer> {
    let mut state = None;
    // A frame leaves the backlog once it is in the stack: one whose decode is refused for lack of
    // budget (answered stale) is tried again with the next frame.
    while let Some(frame) = session.backlog.front() {
        let plane = frame.clone().resolve(decode, &|| token.stopped())?;
        session.backlog.pop_front();
        state = Some(session.planes.push(plane));
    }
    let state =
        state.ok_or_else(|| ServeError::Internal("a Control step without a frame".into()))?;
    let z = model.encode(&state).map_err(|e| token.explain(e))?.mean;
    let plan = session.planner.plan_observed(&z)?;
    let control = plan.controls[..model.controls()].to_vec();
    session.last_plan = Some((plan.controls.clone(), 1));
    let answer = Answer {
        step: session.step,
        control,
        plan: Some(plan),
    };
    session.step += 1;
    Ok(answer)
}
