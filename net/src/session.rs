//! How a process joins the Zenoh network: its endpoints ([`NetArgs`]), its session's
//! configuration (a router or a client, the lease, no scouting unless asked, a secure run's TLS
//! and access rules), and opening and closing a session without ever hanging on a peer that is
//! gone. Every mergebed process (roles, launcher, agents, robots, collect) opens its session here.

use crate::secure::Secure;
use crate::{linger, threads, Error};
use std::path::PathBuf;
use zenoh::Session;

/// How a process joins the Zenoh network.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct NetArgs {
    /// Listen on this Zenoh endpoint (e.g. tcp/0.0.0.0:7447); the process then acts as a router
    /// that others connect to. Repeatable.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Connect to this Zenoh endpoint (e.g. tcp/192.168.1.10:7447). Repeatable.
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// A Zenoh configuration file (JSON5); --listen/--connect still apply on top of it.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Enable multicast scouting (off by default, so that runs never join by accident).
    #[arg(long)]
    pub scouting: bool,
    /// Direct links (set by the launcher for its own processes of a lockstep run on this
    /// machine, never in a secure run): the process is a Zenoh peer that listens on loopback,
    /// the router tells the run's processes of each other, and the plants and the coordinator
    /// connect to every one, so their messages to the vehicles and each other skip the router's
    /// two extra hops. Hidden: a user never needs to give it.
    #[arg(long, hide = true)]
    pub direct: bool,
}

impl NetArgs {
    /// The command line these arguments are parsed from.
    pub fn to_args(&self) -> Vec<String> {
        let mut args = Vec::new();
        for e in &self.listen {
            args.extend(["--listen".into(), e.clone()]);
        }
        for e in &self.connect {
            args.extend(["--connect".into(), e.clone()]);
        }
        if let Some(file) = &self.zenoh_config {
            args.extend(["--zenoh-config".into(), file.display().to_string()]);
        }
        if self.scouting {
            args.push("--scouting".into());
        }
        if self.direct {
            args.push("--direct".into());
        }
        args
    }

    /// How a process with these arguments uses zenoh: as a client only when it neither listens
    /// nor takes its mode from a configuration file.
    pub fn threads(&self) -> threads::Use {
        if self.listen.is_empty() && self.zenoh_config.is_none() {
            threads::Use::Client
        } else {
            threads::Use::Router
        }
    }
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).expect("strings serialize")
}

/// Opens a session: a router when it listens, a client of the given endpoints otherwise. With
/// `secure`, every link is mutual TLS with that identity, and a router enforces the run's access
/// rules. `lease_s` (the scenario's `network.lease_s`) is the link lease: how long a silent peer
/// keeps its session (and its liveliness token).
pub async fn open_session(
    net: &NetArgs,
    secure: Option<&Secure>,
    lease_s: f64,
) -> Result<Session, Error> {
    open(session_config(net, secure, lease_s)?).await
}

async fn open(config: zenoh::Config) -> Result<Session, Error> {
    zenoh::open(config)
        .await
        .map_err(|e| Error::Other(format!("cannot open a Zenoh session: {e}")))
}

/// Sets one key of a zenoh configuration; the error names the key and the value.
pub(crate) fn set_key(config: &mut zenoh::Config, key: &str, value: &str) -> Result<(), String> {
    config
        .insert_json5(key, value)
        .map_err(|e| format!("zenoh configuration {key} = {value}: {e}"))
}

/// A role process's session ([`open_session`]), with direct links when `net.direct` says so:
/// a peer on loopback that `initiates` links to the peers it hears of (the plants and the
/// coordinator) or only accepts them (the vehicles, which never talk to each other, so a run of
/// 100 vehicles has 2 x 100 direct links and not 100 x 100).
pub async fn open_role_session(
    net: &NetArgs,
    secure: Option<&Secure>,
    lease_s: f64,
    initiates: bool,
) -> Result<Session, Error> {
    let mut config = session_config(net, secure, lease_s)?;
    if net.direct && net.listen.is_empty() {
        peer_keys(&mut config, initiates)?;
    }
    open(config).await
}

/// The keys of a direct peer (see [`NetArgs::direct`]).
fn peer_keys(config: &mut zenoh::Config, initiates: bool) -> Result<(), String> {
    let to = if initiates { r#"["peer"]"# } else { "[]" };
    for (k, v) in [
        ("mode", r#""peer""#.to_string()),
        ("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#.to_string()),
        ("scouting/gossip/enabled", "true".to_string()),
        ("scouting/gossip/multihop", "false".to_string()),
        ("scouting/gossip/autoconnect", format!("{{peer: {to}}}")),
        (
            "scouting/gossip/autoconnect_strategy",
            r#"{peer: {to_router: "always", to_peer: "always"}}"#.to_string(),
        ),
    ] {
        set_key(config, k, &v)?;
    }
    Ok(())
}

/// The configuration [`open_session`] opens (a host agent adds to it before it opens).
pub fn session_config(
    net: &NetArgs,
    secure: Option<&Secure>,
    lease_s: f64,
) -> Result<zenoh::Config, Error> {
    if let Some(secure) = secure {
        if net.direct {
            // Direct links would bypass the router, which enforces a secure run's rules.
            return Err(crate::secure::SecureError::Link(
                "--direct cannot be combined with --secure: every link of a secure run goes \
                 through its router, which enforces the run's access rules"
                    .into(),
            )
            .into());
        }
        if let Some(path) = &net.zenoh_config {
            // A file could listen, or make the session a router, where `configure` cannot see
            // it: the refusal to listen and the access rules would be bypassed.
            return Err(crate::secure::SecureError::Link(format!(
                "--zenoh-config {} cannot be combined with --secure: a secure session's links \
                 are set by --listen and --connect only",
                path.display()
            ))
            .into());
        }
        let mut config = plain_config(net, lease_s)?;
        secure.configure(&mut config, &net.listen, &net.connect)?;
        return Ok(config);
    }
    Ok(plain_config(net, lease_s)?)
}

/// [`session_config`] without the keys of a secure run.
fn plain_config(net: &NetArgs, lease_s: f64) -> Result<zenoh::Config, String> {
    linger::check()?;
    let mut config = match &net.zenoh_config {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| format!("--zenoh-config {}: {e}", path.display()))?,
        None => zenoh::Config::default(),
    };
    let set = set_key;
    if net.listen.is_empty() && net.connect.is_empty() && net.zenoh_config.is_none() {
        return Err("give --listen ENDPOINT or --connect ENDPOINT (or --zenoh-config FILE)".into());
    }
    if !net.listen.is_empty() {
        set(&mut config, "mode", r#""router""#)?;
        set(&mut config, "listen/endpoints", &json_list(&net.listen))?;
    } else if net.zenoh_config.is_none() {
        set(&mut config, "mode", r#""client""#)?;
        set(&mut config, "listen/endpoints", "[]")?;
    }
    if !net.connect.is_empty() {
        set(&mut config, "connect/endpoints", &json_list(&net.connect))?;
        // Wait for the peer rather than fail when it starts a little later.
        set(&mut config, "connect/timeout_ms", "30000")?;
        set(
            &mut config,
            "connect/retry",
            "{period_init_ms: 50, period_max_ms: 500, period_increase_factor: 2}",
        )?;
    }
    // Zenoh's default lease is 10 s: a frozen process, or one behind a cut link, would hold its
    // liveliness token that long. Keep-alives go out four times a lease.
    let lease_ms = (lease_s * 1000.0).round() as u64;
    set(
        &mut config,
        "transport/link/tx/lease",
        &lease_ms.to_string(),
    )?;
    let scouting = if net.scouting { "true" } else { "false" };
    set(&mut config, "scouting/multicast/enabled", scouting)?;
    set(&mut config, "scouting/gossip/enabled", scouting)?;
    if !net.scouting {
        // A router waits this long after it starts for scouted peers (500 ms by default, on
        // every launcher start): with scouting off there are none to wait for.
        set(&mut config, "scouting/delay", "0")?;
    }
    if net.direct && !net.listen.is_empty() {
        // The run's router tells its direct peers of each other (gossip, one hop).
        set(&mut config, "scouting/gossip/enabled", "true")?;
    }
    Ok(config)
}

/// A TCP port free on loopback now, taken below the kernel's ephemeral range (32768-60999 by
/// default): a port from bind(0) comes from that range, so between the check and zenoh's own
/// bind any outgoing connection on the machine could be given it. Ports are handed out in turn
/// from a start that depends on the process, so that processes started together do not try the
/// same ones. (The tests' rare "address already in use" came back with this too, so it had
/// another cause: `test_router` retries and names the holder.)
pub fn free_port() -> Result<u16, String> {
    use std::sync::atomic::{AtomicU32, Ordering};
    const FIRST: u32 = 20_000;
    const COUNT: u32 = 12_000;
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let start = std::process::id().wrapping_mul(7919) % COUNT;
    for _ in 0..COUNT {
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let port = (FIRST + (start + n) % COUNT) as u16;
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return Ok(port);
        }
    }
    Err(format!(
        "no free TCP port on loopback in {FIRST}-{}",
        FIRST + COUNT - 1
    ))
}

/// Resolves on Ctrl-C (SIGINT) or SIGTERM: every process then stops and writes what it has.
pub async fn shutdown_signal() {
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(mut term) => {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        }
        Err(_) => {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// Closes a session without ever hanging the process on a peer that is gone.
pub async fn close(session: &Session) {
    let _ = tokio::time::timeout(std::time::Duration::from_secs(2), session.close()).await;
}
