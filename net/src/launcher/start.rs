//! Starting a launch's processes: the hosts' share first ([`on_hosts`]: each host is asked for
//! its processes, and one refusal stops the hosts already asked), then this machine's
//! ([`here`]: the roles inside the launcher, the child processes, the outside plants).

use super::*;

/// Asks every host of the plan to start its processes; the processes the hosts accepted, and
/// the subscriptions that report their exits and tokens on `remote_tx` (kept while the run
/// goes).
pub(super) async fn on_hosts(
    l: &Launch,
    run: &Prepared,
    net: &Network,
    remote_tx: tokio::sync::mpsc::UnboundedSender<RemoteEvent>,
) -> Result<(Vec<Remote>, Vec<zenoh::pubsub::Subscriber<()>>), Error> {
    let mut remotes: Vec<Remote> = Vec::new();
    if l.hosts.is_empty() {
        return Ok((remotes, Vec::new()));
    }
    let (session, id) = (&net.session, &run.id);
    let watch = watch_hosts(session, id, &l.hosts, remote_tx).await?;
    host_client::wait_for_hosts(session, &l.hosts, Duration::from_secs_f64(l.hosts_timeout))
        .await?;
    let mut accepted: Vec<String> = Vec::new();
    for h in &run.plan.hosts_used {
        let mine: Vec<Process> = run
            .plan
            .placed
            .iter()
            .filter(|(_, s)| *s == Site::Host(h.clone()))
            .map(|(p, _)| p.clone())
            .collect();
        let request = spawn_request(l, run, net, mine.clone())?;
        let refusal = match host_client::ask(session, h, &request, &net.sent, ASK_TIMEOUT).await {
            Ok(HostReply::Accepted { .. }) => None,
            Ok(HostReply::Refused { code, reason }) => Some(Error::Refused {
                host: h.clone(),
                code,
                reason,
            }),
            Ok(other) => Some(Error::Other(format!(
                "host {h} answered the spawn request with {other:?}"
            ))),
            Err(e) => Some(Error::Other(e)),
        };
        if let Some(why) = refusal {
            for done in &accepted {
                let stop = HostRequest::Stop { run_id: id.clone() };
                let _ = host_client::ask(session, done, &stop, &net.sent, ASK_TIMEOUT).await;
            }
            return Err(why);
        }
        accepted.push(h.clone());
        remotes.extend(mine.into_iter().map(|process| Remote {
            host: h.clone(),
            process,
            exit: None,
        }));
    }
    Ok((remotes, watch))
}

/// What a host is asked to start: `processes`, with, in a secure run, each one's own
/// identity's certificate.
fn spawn_request(
    l: &Launch,
    run: &Prepared,
    net: &Network,
    processes: Vec<Process>,
) -> Result<HostRequest, Error> {
    let credentials = match &run.secure {
        None => Vec::new(),
        Some(secure) => processes
            .iter()
            .flat_map(Process::members)
            .map(|m| {
                let identity = Identity::of(m);
                let (cert_pem, key_pem) = secure.credential_of(&identity)?;
                Ok(mergebed_protocol::host::Credential {
                    identity: identity.name(),
                    cert_pem,
                    key_pem,
                })
            })
            .collect::<Result<_, SecureError>>()?,
    };
    Ok(HostRequest::Spawn(SpawnRequest {
        credentials,
        protocol: mergebed_protocol::host::HOST_PROTOCOL,
        wire_protocol: mergebed_protocol::wire::PROTOCOL_VERSION,
        run_id: run.id.clone(),
        scenario: l.scenario.to_toml(),
        scenario_hash: l.scenario.hash(),
        mode: l.mode,
        clock: l.clock,
        speed: l.speed,
        plants: l.total_plants(),
        processes,
        monitor: net.live.is_some(),
        record: l.record.is_some(),
    }))
}

/// Starts this machine's share: the roles placed inside the launcher (they subscribe before any
/// process starts, as the coordinator process is started first), the child processes, and the
/// outside plants (robots are started here; anyone else's is waited for). `common`: every role
/// process's arguments ([`RoleArgs::to_args`]).
pub(super) fn here(
    l: &Launch,
    run: &Prepared,
    session: &zenoh::Session,
    exe: &Path,
    common: &[String],
) -> Result<(Vec<Hosted>, Children), String> {
    let record = l.record.as_ref().map(|_| run.recordings_dir.as_path());
    let stderr = || {
        if l.quiet {
            Stdio::null()
        } else {
            Stdio::inherit()
        }
    };
    let mut hosted: Vec<Hosted> = Vec::new();
    for (p, site) in &run.plan.placed {
        if *site == Site::Launcher {
            hosted.push(Hosted::start(p, &p.argv(common, record), session)?);
        }
    }
    let mut children: Children = Vec::new();
    for (p, site) in &run.plan.placed {
        if *site != Site::Local {
            continue;
        }
        let child = p
            .start_command(exe, common, record, stderr())
            .spawn()
            .map_err(|e| format!("cannot start the {} process: {e}", p.name()))?;
        children.push((p.name(), child));
    }
    for (p, o) in l.outside_plants() {
        let mut vehicles = o.vehicles.clone();
        vehicles.sort_unstable();
        let list = crate::args::ids_text(&vehicles);
        let own = [
            "--id".to_string(),
            p.to_string(),
            "--vehicles".into(),
            list_arg(&vehicles),
        ];
        match &o.robots {
            Some(file) => {
                let file = file
                    .canonicalize()
                    .map_err(|e| format!("--robots {}: {e}", file.display()))?;
                let mut argv = vec!["robots".to_string()];
                argv.extend(common.iter().cloned());
                argv.extend(own);
                argv.extend(["--config".into(), file.display().to_string()]);
                let child = process_line::child_command(exe, &argv, stderr())
                    .spawn()
                    .map_err(|e| format!("cannot start the robots process: {e}"))?;
                children.push((format!("robots (plant {p}, vehicles {list})"), child));
            }
            None => {
                // Its figures come over Zenoh (the inbox), not through this machine's folder.
                let mut argv = vec!["mergebed".to_string(), "plant".to_string()];
                let mut rest = common.iter();
                while let Some(a) = rest.next() {
                    if a == "--figures" {
                        rest.next();
                    } else {
                        argv.push(a.clone());
                    }
                }
                argv.extend(own);
                eprintln!(
                    "plant {p} (vehicles {list}) is outside this launcher: the run starts once it joins, e.g.\n  {}\n(from another machine: its own copy of the scenario file, and --connect to an address of this one)",
                    argv.join(" ")
                );
            }
        }
    }
    Ok((hosted, children))
}

/// Says what runs where.
pub(super) fn announce(l: &Launch, run: &Prepared, net: &Network, remotes: &[Remote]) {
    eprintln!(
        "run {}: {} processes ({} vehicles, {} per process), {} clock, {} mode",
        run.id,
        run.plan.placed.len(),
        run.plan.spec.schedule().len(),
        l.per_process.max(1),
        l.clock,
        l.mode
    );
    for h in &run.plan.hosts_used {
        let on: Vec<String> = remotes
            .iter()
            .filter(|r| r.host == *h)
            .map(|r| r.process.name())
            .collect();
        eprintln!("  on host {h}: {}", on.join(", "));
    }
    if let Some(s) = &run.secure {
        eprintln!(
            "secure run: mutual TLS on {}, certificates in {}",
            net.children_connect.join(", "),
            s.dir().display()
        );
    }
}
