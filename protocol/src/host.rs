//! What a launcher and a machine's agent (`mergebed host`) say to each other: the requests and
//! replies (JSON, one query on `mergebed-host/<name>/request` and its reply), the exit reports
//! an agent publishes on `mergebed-host/<name>/exit`, and the confirmation answers. PROTOCOL.md,
//! "Host agents", describes the exchange; the keys are [`crate::keys::HostKeys`]'.
//!
//! Only the messages live here, so that another launcher or agent can speak them with this
//! crate alone; what an agent checks before it starts anything, and how it starts a process,
//! are mergebed-net's (`host`).

use crate::ids::{Clock, Mode, VehicleId};
use crate::keys::Member;
use serde::{Deserialize, Serialize};

/// The version of the host requests and replies; a request of another version is refused.
/// 4: a refusal carries its [`Refusal`] code. 3: spawn and stop requests are confirmed with the
/// run's launcher, and a secure run's spawn request carries each process's certificate
/// (`credentials`). 2 added `wire_protocol`.
pub const HOST_PROTOCOL: u32 = 4;

/// What the launcher answers a confirmation query with the digest of a request it sent.
pub const CONFIRMED: &str = "sent";
/// ... and of one it did not send.
pub const NOT_CONFIRMED: &str = "not sent";

/// What a launcher asks an agent (JSON, one query on `mergebed-host/<name>/request`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum HostRequest {
    /// Start these processes of a run.
    Spawn(SpawnRequest),
    /// Stop the processes of this run (SIGTERM: they write what they measured).
    Stop { run_id: String },
    /// The exits so far of this run (and what still runs).
    Status { run_id: String },
}

/// The processes of one run that an agent is to start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpawnRequest {
    /// [`HOST_PROTOCOL`].
    pub protocol: u32,
    /// [`crate::wire::PROTOCOL_VERSION`]: what the run's processes speak on the wire.
    pub wire_protocol: u16,
    pub run_id: String,
    /// The run's scenario, as TOML text (overrides applied).
    pub scenario: String,
    /// The scenario's hash (`Scenario::hash`: hex SHA-256 of its canonical TOML); the agent
    /// checks it gets the same.
    pub scenario_hash: String,
    pub mode: Mode,
    pub clock: Clock,
    pub speed: f64,
    pub plants: u32,
    pub processes: Vec<Process>,
    /// Start the processes with `--monitor` (a live view).
    #[serde(default)]
    pub monitor: bool,
    /// Record each process (`--record`, bare) and send the recordings back with the exits.
    #[serde(default)]
    pub record: bool,
    /// A secure run: the certificate and key of each identity the processes are, one each.
    #[serde(default)]
    pub credentials: Vec<Credential>,
}

/// One identity's certificate and private key (PEM), for a process an agent starts in a secure
/// run. It travels only over the run's mutual-TLS link, inside a request only the agent's
/// identity may receive.
#[derive(Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Credential {
    /// The identity's name (`vehicle-3`, `plant-0`, ...).
    pub identity: String,
    pub cert_pem: String,
    pub key_pem: String,
}

impl std::fmt::Debug for Credential {
    // Never print a private key.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credential")
            .field("identity", &self.identity)
            .finish_non_exhaustive()
    }
}

/// One process an agent may start: a role of a run, never anything else.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "role", rename_all = "lowercase", deny_unknown_fields)]
pub enum Process {
    Coordinator,
    Plant {
        id: u32,
        /// The vehicles it owns, when the launcher fixes them (a run with robots or an
        /// outside plant); otherwise the plant's share of the round robin.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        vehicles: Option<Vec<VehicleId>>,
    },
    Vehicle {
        id: VehicleId,
    },
    /// Many vehicles in one process (`mergebed vehicles --ids`).
    Vehicles {
        ids: Vec<VehicleId>,
    },
}

impl Process {
    /// The members of the run the process is.
    pub fn members(&self) -> Vec<Member> {
        match self {
            Process::Coordinator => vec![Member::Coordinator],
            Process::Plant { id, .. } => vec![Member::Plant(*id)],
            Process::Vehicle { id } => vec![Member::Vehicle(*id)],
            Process::Vehicles { ids } => ids.iter().map(|v| Member::Vehicle(*v)).collect(),
        }
    }

    /// How it is named in messages and logs: `coordinator`, `plant 0`, `vehicle 3`,
    /// `vehicles 1-3,5`.
    pub fn name(&self) -> String {
        match self {
            Process::Coordinator => "coordinator".into(),
            Process::Plant { id, .. } => format!("plant {id}"),
            Process::Vehicle { id } => format!("vehicle {id}"),
            Process::Vehicles { ids } => {
                let mut ids = ids.clone();
                ids.sort_unstable();
                format!("vehicles {}", crate::ids::ids_text(&ids))
            }
        }
    }
}

/// What an agent answers (JSON, one reply per request).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum HostReply {
    /// The processes were started.
    Accepted {
        run_id: String,
        processes: Vec<String>,
    },
    /// Nothing was done: the kind (for a program to branch on) and the reason (for a person).
    Refused { code: Refusal, reason: String },
    /// The run's processes are being stopped.
    Stopping { run_id: String },
    /// The exits of the run so far and the processes still running.
    Status {
        run_id: String,
        exits: Vec<ProcessExit>,
        running: Vec<String>,
    },
}

/// Why an agent refused a request: a stable code beside the reason in prose, so that a launcher,
/// a script or a test can tell a busy agent from a malformed request without reading English.
/// The launcher prints it as `error[agent-<code>]` (docs/errors.md lists them all).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(into = "&'static str", try_from = "String")]
pub enum Refusal {
    /// Over the agent's request rate; looked at no further.
    TooManyRequests,
    /// Larger than the agent reads (the request, or its scenario).
    TooLarge,
    /// Not a host request: no payload, not JSON, an unknown request, role or field.
    Malformed,
    /// Another version of the host protocol or of the wire protocol.
    WrongVersion,
    /// A field the agent does not take: a run id that is no name, the `sim` clock, a speed, no
    /// process, a process asked for twice.
    BadRequest,
    /// The scenario does not parse, is not the one its hash names, has more vehicles than an
    /// agent serves, or the run cannot be built from it.
    BadScenario,
    /// A process is no member of the run (a vehicle the scenario lacks, a plant past the run's).
    NotAMember,
    /// More processes at once than the agent's `--max-processes`.
    TooManyProcesses,
    /// The agent serves another run until it ends.
    Busy,
    /// The agent already serves this run: its processes are started once.
    AlreadyStarted,
    /// The agent has no run of that id (to stop or to tell the status of).
    NoSuchRun,
    /// No launcher of the run is alive, or none answered the confirmation.
    NoLauncher,
    /// The run's launcher did not confirm the request: someone else sent it.
    NotConfirmed,
    /// The certificates do not fit: a secure agent asked without them, or for another run, or
    /// an agent without `--secure` given some.
    Credentials,
    /// The request was fine but the agent could not carry it out (a folder, a process that
    /// did not start).
    Failed,
}

impl Refusal {
    /// Every code, for docs and tests.
    pub const ALL: [Refusal; 15] = [
        Refusal::TooManyRequests,
        Refusal::TooLarge,
        Refusal::Malformed,
        Refusal::WrongVersion,
        Refusal::BadRequest,
        Refusal::BadScenario,
        Refusal::NotAMember,
        Refusal::TooManyProcesses,
        Refusal::Busy,
        Refusal::AlreadyStarted,
        Refusal::NoSuchRun,
        Refusal::NoLauncher,
        Refusal::NotConfirmed,
        Refusal::Credentials,
        Refusal::Failed,
    ];

    /// The code as it travels (`busy`, `too-many-requests`, ...): the one place it is written
    /// (serde reads and writes a refusal through it).
    pub fn code(self) -> &'static str {
        match self {
            Refusal::TooManyRequests => "too-many-requests",
            Refusal::TooLarge => "too-large",
            Refusal::Malformed => "malformed",
            Refusal::WrongVersion => "wrong-version",
            Refusal::BadRequest => "bad-request",
            Refusal::BadScenario => "bad-scenario",
            Refusal::NotAMember => "not-a-member",
            Refusal::TooManyProcesses => "too-many-processes",
            Refusal::Busy => "busy",
            Refusal::AlreadyStarted => "already-started",
            Refusal::NoSuchRun => "no-such-run",
            Refusal::NoLauncher => "no-launcher",
            Refusal::NotConfirmed => "not-confirmed",
            Refusal::Credentials => "credentials",
            Refusal::Failed => "failed",
        }
    }
}

impl From<Refusal> for &'static str {
    fn from(r: Refusal) -> &'static str {
        r.code()
    }
}

impl TryFrom<String> for Refusal {
    type Error = String;
    fn try_from(code: String) -> Result<Refusal, String> {
        Refusal::ALL
            .into_iter()
            .find(|r| r.code() == code)
            .ok_or_else(|| format!("unknown refusal code `{code}`"))
    }
}

/// One process's end, as its agent saw it (published on `mergebed-host/<name>/exit` and kept
/// for `status`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessExit {
    pub run_id: String,
    pub host: String,
    pub process: Process,
    /// The exit code, if it exited.
    pub code: Option<i32>,
    /// The signal that ended it, if one did.
    pub signal: Option<i32>,
    /// The agent stopped it (and why), rather than it ending on its own.
    pub stopped: Option<String>,
    /// The figures it wrote (one per member; a `vehicles` process has several).
    pub figures: Vec<serde_json::Value>,
    /// Its members that left no figures.
    pub missing: Vec<Member>,
    /// The recordings it made (a `record` request), one per member.
    #[serde(default)]
    pub recordings: Vec<Recording>,
}

/// One member's recording (MCAP, bare: the feed and the wire messages), base64 in the JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recording {
    pub member: Member,
    pub mcap_base64: String,
}

impl Recording {
    /// The MCAP bytes.
    pub fn bytes(&self) -> Result<Vec<u8>, String> {
        use base64::Engine as _;
        base64::engine::general_purpose::STANDARD
            .decode(&self.mcap_base64)
            .map_err(|e| format!("the recording of {} is not base64: {e}", self.member))
    }
}

impl ProcessExit {
    pub fn success(&self) -> bool {
        self.code == Some(0)
    }

    /// `exit code 2`, `signal 9`, with why it was stopped.
    pub fn describe(&self) -> String {
        let how = match (self.code, self.signal) {
            (Some(c), _) => format!("exit code {c}"),
            (None, Some(s)) => format!("signal {s}"),
            (None, None) => "unknown end".into(),
        };
        match &self.stopped {
            Some(why) => format!("{how}, stopped: {why}"),
            None => how,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refusal_travels_as_its_code() {
        for r in Refusal::ALL {
            let json = serde_json::to_string(&r).unwrap();
            assert_eq!(json, format!("\"{}\"", r.code()));
            assert_eq!(serde_json::from_str::<Refusal>(&json).unwrap(), r);
        }
        let reply = HostReply::Refused {
            code: Refusal::Busy,
            reason: "host b is busy".into(),
        };
        let json = serde_json::to_string(&reply).unwrap();
        assert_eq!(
            json,
            r#"{"refused":{"code":"busy","reason":"host b is busy"}}"#
        );
    }
}
