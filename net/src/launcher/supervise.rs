//! The launch while it runs: its processes here (children and roles inside the launcher) and
//! on the hosts, their exits, interrupts, the hosts' grace, until every process is over.

use super::*;

/// How long a host has to answer a request.
pub(super) const ASK_TIMEOUT: Duration = Duration::from_secs(5);

/// Once the run is over on this machine, how long the hosts still have to report their
/// processes' exits before they are told to stop them (then they get their agent's grace).
pub(super) const REMOTE_GRACE: Duration = Duration::from_secs(10);

/// The child processes of a launch on this machine, each with the name it is reported by.
pub(super) type Children = Vec<(String, Child)>;

/// A role running as a task of the launcher (`--place coordinator=launcher`, `plant=launcher`).
pub(super) struct Hosted {
    pub(super) name: String,
    pub(super) is_coordinator: bool,
    pub(super) task: tokio::task::JoinHandle<Result<(), crate::Error>>,
    /// Dropping it stops the role too, so it is kept until then.
    pub(super) stop: Option<tokio::sync::oneshot::Sender<()>>,
    pub(super) done: bool,
}

impl Hosted {
    /// Starts `process` with the command line its process would get (`argv`).
    pub(super) fn start(
        process: &Process,
        argv: &[String],
        session: &zenoh::Session,
    ) -> Result<Hosted, String> {
        let role = crate::roles::InLauncher::parse(argv)?;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let stop: crate::roles::Stop = Box::pin(async move {
            let _ = rx.await;
        });
        Ok(Hosted {
            name: process.name(),
            is_coordinator: *process == Process::Coordinator,
            task: tokio::spawn(role.run(session.clone(), stop)),
            stop: Some(tx),
            done: false,
        })
    }

    /// Tells it to stop and write its figures, as SIGTERM tells a process.
    pub(super) fn interrupt(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
    }

    /// Once it has finished: what went wrong, if anything.
    pub(super) async fn finished(&mut self) -> Option<Option<String>> {
        if self.done || !self.task.is_finished() {
            return None;
        }
        self.done = true;
        Some(match (&mut self.task).await {
            Ok(Ok(())) => None,
            Ok(Err(e)) => Some(format!("{} ({e})", self.name)),
            Err(e) => Some(format!("{} ({e})", self.name)),
        })
    }
}

/// A process on a host, and its exit once reported.
pub(super) struct Remote {
    pub(super) host: String,
    pub(super) process: Process,
    pub(super) exit: Option<ProcessExit>,
}

/// What the hosts tell the launcher while a run goes.
pub(super) enum RemoteEvent {
    Exit(ProcessExit),
    /// A host's token came (`true`) or went.
    Host(String, bool),
}

/// Subscribes to the exit publications of run `id` from each of `hosts`, and to their tokens
/// coming and going (each host's own keys: in a secure run those are the launcher's rights).
pub(super) async fn watch_hosts(
    session: &zenoh::Session,
    id: &str,
    hosts: &[String],
    tx: tokio::sync::mpsc::UnboundedSender<RemoteEvent>,
) -> Result<Vec<zenoh::pubsub::Subscriber<()>>, String> {
    let mut subscribers = Vec::new();
    for name in hosts {
        let keys = HostKeys::new(name);
        let exits_tx = tx.clone();
        let run = id.to_string();
        let exits = session
            .declare_subscriber(keys.exits())
            .callback(move |sample| {
                if let Ok(e) = serde_json::from_slice::<ProcessExit>(&sample.payload().to_bytes()) {
                    if e.run_id == run {
                        let _ = exits_tx.send(RemoteEvent::Exit(e));
                    }
                }
            })
            .await
            .map_err(|e| format!("cannot watch host {name}'s exits: {e}"))?;
        let tokens_tx = tx.clone();
        let tokens = session
            .liveliness()
            .declare_subscriber(keys.alive())
            .callback(move |sample| {
                if let Some(name) = HostKeys::name_of_token(sample.key_expr().as_str()) {
                    let up = sample.kind() == zenoh::sample::SampleKind::Put;
                    let _ = tokens_tx.send(RemoteEvent::Host(name.to_string(), up));
                }
            })
            .await
            .map_err(|e| format!("cannot watch host {name}: {e}"))?;
        subscribers.extend([exits, tokens]);
    }
    Ok(subscribers)
}

/// Takes a host's report of one of its processes' end (once; a repeat is ignored): its
/// figures go into the run's figures folder. What went wrong, if anything.
pub(super) fn record_exit(
    remotes: &mut [Remote],
    exit: ProcessExit,
    figures_dir: &Path,
    recordings_dir: &Path,
) -> Option<String> {
    let r = remotes
        .iter_mut()
        .find(|r| r.host == exit.host && r.process == exit.process && r.exit.is_none())?;
    let name = format!("{} on host {}", r.process.name(), r.host);
    let members = r.process.members();
    let mut problems = Vec::new();
    for v in &exit.figures {
        match serde_json::from_value::<ProcessFigures>(v.clone()) {
            Ok(f) if members.contains(&f.member) => {
                let file = figures_dir.join(f.file_name());
                let written = std::fs::create_dir_all(figures_dir).and_then(|_| {
                    std::fs::write(&file, serde_json::to_vec(&f).expect("figures serialize"))
                });
                if let Err(e) = written {
                    problems.push(format!("{}: {e}", file.display()));
                }
            }
            Ok(f) => problems.push(format!("figures of {} from it, which it is not", f.member)),
            Err(e) => problems.push(format!("figures that do not parse ({e})")),
        }
    }
    for rec in &exit.recordings {
        if !members.contains(&rec.member) {
            problems.push(format!("a recording of {}, which it is not", rec.member));
            continue;
        }
        let file = process_line::recording_file(recordings_dir, rec.member);
        let written = rec.bytes().and_then(|b| {
            std::fs::create_dir_all(recordings_dir)
                .and_then(|_| std::fs::write(&file, b))
                .map_err(|e| format!("{}: {e}", file.display()))
        });
        if let Err(e) = written {
            problems.push(e);
        }
    }
    if !exit.success() {
        problems.insert(0, exit.describe());
    }
    r.exit = Some(exit);
    (!problems.is_empty()).then(|| format!("{name} ({})", problems.join("; ")))
}

pub(super) fn interrupt(child: &Child) {
    if let Some(pid) = child.id() {
        // SAFETY: kill(2) with a pid we spawned and still own; no memory is touched.
        unsafe {
            libc::kill(pid as libc::pid_t, libc::SIGINT);
        }
    }
}

/// A process started on this machine, and whether it has ended.
pub(super) struct Local {
    pub(super) name: String,
    pub(super) child: Child,
    pub(super) ended: bool,
}

/// Where the run stands for the processes it still waits for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Stage {
    /// Every process runs until it ends by itself.
    Running,
    /// Every process was told to stop and write what it measured (Ctrl-C, the timeout, or a
    /// plant that died); whatever still runs here at `kill_at` is killed.
    Interrupted {
        kill_at: Option<tokio::time::Instant>,
    },
}

/// What the launcher still waits for from the hosts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum HostsWait {
    /// The run goes on here.
    Running,
    /// The run is over here: the hosts have until `until` to report their processes' exits.
    Reporting { until: tokio::time::Instant },
    /// They were told to stop those processes, and have until `until` (their agents' grace).
    Stopping { until: tokio::time::Instant },
}

/// What the hosts' side of the supervision asks for next.
pub(super) enum HostsStep {
    Wait,
    /// Tell these hosts to stop the run's processes.
    Stop(Vec<String>),
    /// Stop waiting: what is still out is counted as failed.
    GiveUp,
}

/// Every process of a run, wherever it runs (children of this process, roles inside it, and
/// processes on hosts), and where their supervision stands: explicit states instead of flags.
pub(super) struct Supervisor {
    pub(super) local: Vec<Local>,
    pub(super) hosted: Vec<Hosted>,
    pub(super) remotes: Vec<Remote>,
    pub(super) stage: Stage,
    pub(super) hosts: HostsWait,
    /// What did not end cleanly, by name and why.
    pub(super) failed: Vec<String>,
    pub(super) quiet: bool,
}

impl Supervisor {
    pub(super) fn new(
        local: Children,
        hosted: Vec<Hosted>,
        remotes: Vec<Remote>,
        quiet: bool,
    ) -> Supervisor {
        Supervisor {
            local: local
                .into_iter()
                .map(|(name, child)| Local {
                    name,
                    child,
                    ended: false,
                })
                .collect(),
            hosted,
            remotes,
            stage: Stage::Running,
            hosts: HostsWait::Running,
            failed: Vec::new(),
            quiet,
        }
    }

    pub(super) fn interrupted(&self) -> bool {
        matches!(self.stage, Stage::Interrupted { .. })
    }

    /// The coordinator has ended, wherever it ran: the run is over.
    pub(super) fn coordinator_done(&self) -> bool {
        self.local
            .iter()
            .any(|l| l.ended && l.name == "coordinator")
            || self.hosted.iter().any(|h| h.done && h.is_coordinator)
            || self
                .remotes
                .iter()
                .any(|r| r.exit.is_some() && r.process == Process::Coordinator)
    }

    pub(super) fn local_pending(&self) -> bool {
        self.local.iter().any(|l| !l.ended) || self.hosted.iter().any(|h| !h.done)
    }

    pub(super) fn pending(&self) -> bool {
        self.local_pending() || self.remotes.iter().any(|r| r.exit.is_none())
    }

    /// The hosts with a process of the run that has not reported its exit.
    pub(super) fn pending_hosts(&self) -> Vec<String> {
        let mut h: Vec<String> = self
            .remotes
            .iter()
            .filter(|r| r.exit.is_none())
            .map(|r| r.host.clone())
            .collect();
        h.sort();
        h.dedup();
        h
    }

    /// Takes the ends of the processes here. True when a plant died before the run ended: it
    /// took its bodies with it, so the run cannot finish and should end now with what was
    /// measured (rather than at the timeout).
    pub(super) async fn reap(&mut self) -> bool {
        let mut plant_died = false;
        for i in 0..self.local.len() {
            let l = &mut self.local[i];
            if l.ended {
                continue;
            }
            let ok = match l.child.try_wait() {
                Ok(None) => continue,
                Ok(Some(s)) if s.success() => true,
                Ok(Some(s)) => {
                    self.failed.push(format!("{} ({s})", l.name));
                    false
                }
                Err(e) => {
                    self.failed.push(format!("{} ({e})", l.name));
                    false
                }
            };
            l.ended = true;
            let name = l.name.clone();
            let plant = name.starts_with("plant") || name.starts_with("robots");
            if plant && !ok && !self.coordinator_done() && !self.interrupted() {
                if !self.quiet {
                    eprintln!(
                        "{name} died before the run ended: the run cannot finish without its bodies"
                    );
                }
                plant_died = true;
            }
        }
        for h in &mut self.hosted {
            if let Some(problem) = h.finished().await {
                self.failed.extend(problem);
            }
        }
        plant_died
    }

    /// Tells every process to stop and write what it measured; the hosts to tell are returned.
    pub(super) fn interrupt(&mut self, now: tokio::time::Instant) -> Vec<String> {
        for l in self.local.iter().filter(|l| !l.ended) {
            interrupt(&l.child);
        }
        for h in &mut self.hosted {
            h.interrupt();
        }
        self.stage = Stage::Interrupted {
            kill_at: Some(now + Duration::from_secs(10)),
        };
        self.pending_hosts()
    }

    /// After an interrupt's grace: kills what still runs here.
    pub(super) async fn kill_overdue(&mut self, now: tokio::time::Instant) {
        let Stage::Interrupted { kill_at: Some(at) } = self.stage else {
            return;
        };
        if now < at {
            return;
        }
        for l in self.local.iter_mut().filter(|l| !l.ended) {
            let _ = l.child.kill().await;
            self.failed
                .push(format!("{} (killed after the grace period)", l.name));
            l.ended = true;
        }
        for h in self.hosted.iter_mut().filter(|h| !h.done) {
            h.task.abort();
            h.done = true;
            self.failed
                .push(format!("{} (stopped after the grace period)", h.name));
        }
        self.stage = Stage::Interrupted { kill_at: None };
    }

    /// The hosts' side: once the run is over here they get [`REMOTE_GRACE`] to report, then
    /// are told to stop what still runs, then given up on.
    pub(super) fn hosts_step(&mut self, now: tokio::time::Instant) -> HostsStep {
        match self.hosts {
            HostsWait::Running => {
                if !self.local_pending() && (self.coordinator_done() || self.interrupted()) {
                    self.hosts = HostsWait::Reporting {
                        until: now + REMOTE_GRACE,
                    };
                }
                HostsStep::Wait
            }
            HostsWait::Reporting { until } if now >= until => {
                self.hosts = HostsWait::Stopping {
                    until: now + process_line::STOP_GRACE + ASK_TIMEOUT,
                };
                HostsStep::Stop(self.pending_hosts())
            }
            HostsWait::Stopping { until } if now >= until => {
                for r in self.remotes.iter().filter(|r| r.exit.is_none()) {
                    self.failed.push(format!(
                        "{} on host {} (no exit reported)",
                        r.process.name(),
                        r.host
                    ));
                }
                HostsStep::GiveUp
            }
            _ => HostsStep::Wait,
        }
    }

    /// Everything here has ended (or the run goes on here): whether the hosts are polled.
    pub(super) fn hosts_over_here(&self) -> bool {
        self.hosts != HostsWait::Running
    }
}

/// What the supervisor needs to reach the hosts and to file their processes' exits.
pub(super) struct Watch<'a> {
    pub(super) session: &'a zenoh::Session,
    pub(super) id: &'a str,
    pub(super) sent: &'a host_client::SentRequests,
    pub(super) remote_tx: tokio::sync::mpsc::UnboundedSender<RemoteEvent>,
    pub(super) figures_dir: &'a Path,
    pub(super) recordings_dir: &'a Path,
}

impl Watch<'_> {
    /// Asks each of `hosts`, in the background; the exits a `status` reply lists come back as
    /// events.
    pub(super) fn ask_all(&self, hosts: Vec<String>, request: HostRequest) {
        for h in hosts {
            let session = self.session.clone();
            let request = request.clone();
            let tx = self.remote_tx.clone();
            let sent = self.sent.clone();
            tokio::spawn(async move {
                if let Ok(HostReply::Status { exits, .. }) =
                    host_client::ask(&session, &h, &request, &sent, ASK_TIMEOUT).await
                {
                    for e in exits {
                        let _ = tx.send(RemoteEvent::Exit(e));
                    }
                }
            });
        }
    }

    pub(super) fn stop(&self) -> HostRequest {
        HostRequest::Stop {
            run_id: self.id.to_string(),
        }
    }

    pub(super) fn status(&self) -> HostRequest {
        HostRequest::Status {
            run_id: self.id.to_string(),
        }
    }
}

impl Supervisor {
    /// Waits for every process, here and on the hosts, until all have ended or the hosts are
    /// given up on; Ctrl-C, `deadline` or a plant that dies interrupts them all (they write
    /// what they have).
    pub(super) async fn supervise(
        &mut self,
        w: &Watch<'_>,
        remote_rx: &mut tokio::sync::mpsc::UnboundedReceiver<RemoteEvent>,
        deadline: tokio::time::Instant,
    ) {
        let mut poll = tokio::time::interval(Duration::from_secs(1));
        let mut poll_hosts: std::collections::BTreeSet<String> = Default::default();
        let ctrl_c = crate::shutdown_signal();
        tokio::pin!(ctrl_c);
        let interrupt_run = |sup: &mut Supervisor| {
            if !sup.quiet {
                eprintln!("interrupting the run: every process writes what it measured");
            }
            let hosts = sup.interrupt(tokio::time::Instant::now());
            w.ask_all(hosts, w.stop());
        };
        loop {
            // A plant that died ends the run at once, even if nothing else is left to wait for
            // (the report says it was interrupted).
            if self.reap().await && !self.interrupted() {
                interrupt_run(self);
            }
            if !self.pending() {
                break;
            }
            let mut interrupt_now = false;
            let now = tokio::time::Instant::now();
            self.kill_overdue(now).await;
            match self.hosts_step(now) {
                HostsStep::Wait => {}
                // Over here, still running there: stop them, and give them the agent's grace.
                HostsStep::Stop(hosts) => w.ask_all(hosts, w.stop()),
                HostsStep::GiveUp => break,
            }
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(20)) => {}
                Some(event) = remote_rx.recv() => match event {
                    RemoteEvent::Exit(exit) => {
                        if let Some(problem) = record_exit(&mut self.remotes, exit, w.figures_dir, w.recordings_dir) {
                            self.failed.push(problem);
                        }
                    }
                    RemoteEvent::Host(h, up) => {
                        if self.remotes.iter().any(|r| r.host == h && r.exit.is_none()) {
                            if up {
                                // Back after a cut: ask what happened meanwhile.
                                poll_hosts.insert(h.clone());
                                w.ask_all(vec![h], w.status());
                            } else if !self.quiet {
                                eprintln!("host {h} went away; its processes are waited for until it comes back or the run ends");
                            }
                        }
                    }
                },
                _ = poll.tick(), if self.hosts_over_here() || !poll_hosts.is_empty() => {
                    // Exits are published as they happen; when the run is over here (or a host
                    // came back), ask too, in case a publication was missed.
                    let mut hosts = self.pending_hosts();
                    if !self.hosts_over_here() {
                        hosts.retain(|h| poll_hosts.contains(h));
                    }
                    w.ask_all(hosts, w.status());
                }
                _ = &mut ctrl_c, if !self.interrupted() => interrupt_now = true,
                _ = tokio::time::sleep_until(deadline), if !self.interrupted() => interrupt_now = true,
            }
            if interrupt_now && !self.interrupted() {
                interrupt_run(self);
            }
        }
    }
}
