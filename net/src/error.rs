//! What goes wrong in starting, joining or securing a run, by kind: the errors a caller or a
//! test branches on (launch, agent, membership, scenario, secure) are variants with a stable
//! [`code`](Error::code), and `mergebed` prints that code as `error[CODE]: ...` (docs/errors.md
//! lists every code). What nobody branches on stays [`Error::Other`], prose only.

use mergebed_common::scenario::ScenarioError;
use mergebed_protocol::host::Refusal;
use mergebed_run::spec::NotInRun;

/// An error of the Zenoh side: a launch, an agent, a role process.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// The scenario does not parse, is invalid, or cannot run this way; `origin` says where it
    /// came from (a file, `--set`).
    #[error("{origin}: {source}")]
    Scenario {
        origin: String,
        source: ScenarioError,
    },
    /// A member that is not the run's; `given` says how it was given (`--id 6`, `--place`).
    #[error("{given}: {source}")]
    NotInRun { given: String, source: NotInRun },
    /// The certificate set, or how a secure run is set up.
    #[error(transparent)]
    Secure(#[from] SecureError),
    /// A host agent refused its share of the run.
    #[error("host {host} refused the run: {reason}")]
    Refused {
        host: String,
        code: Refusal,
        reason: String,
    },
    /// Agents of `--hosts` that did not join in time.
    #[error(
        "--hosts: no agent of {} joined within {within_s} s (start `mergebed host --connect \
         ENDPOINT --name NAME` on each, with ENDPOINT an address of this launcher's --listen)",
        .hosts.join(", ")
    )]
    AgentsMissing { hosts: Vec<String>, within_s: f64 },
    /// `--hosts` or `--place` that cannot be: a host listed twice or taken, a placement of
    /// something that is not the run's, or placed twice.
    #[error("{0}")]
    Placement(String),
    /// A work folder that is not the user's own and private (the agent's, a run's).
    #[error("{0}")]
    UnsafeFolder(String),
    /// Anything else: what went wrong, in prose.
    #[error("{0}")]
    Other(String),
}

impl Error {
    /// The stable code of the kind (`None` for [`Error::Other`]).
    pub fn code(&self) -> Option<String> {
        Some(match self {
            Error::Scenario { source, .. } => source.code().into(),
            Error::NotInRun { source, .. } => source.code().into(),
            Error::Secure(e) => e.code().into(),
            Error::Refused { code, .. } => format!("agent-{}", code.code()),
            Error::AgentsMissing { .. } => "agents-missing".into(),
            Error::Placement(_) => "bad-placement".into(),
            Error::UnsafeFolder(_) => "unsafe-folder".into(),
            Error::Other(_) => return None,
        })
    }

    /// A scenario error, from `origin`.
    pub fn scenario(origin: impl std::fmt::Display, source: ScenarioError) -> Error {
        Error::Scenario {
            origin: origin.to_string(),
            source,
        }
    }

    /// A member that is not the run's, as `given`.
    pub fn not_in_run(given: impl std::fmt::Display, source: NotInRun) -> Error {
        Error::NotInRun {
            given: given.to_string(),
            source,
        }
    }

    /// The same error with `context` (a file, a flag) in front of what it says; the kind and
    /// its code stay.
    pub fn context(self, context: impl std::fmt::Display) -> Error {
        match self {
            Error::Scenario { origin, source } => Error::Scenario {
                origin: format!("{context}: {origin}"),
                source,
            },
            Error::NotInRun { given, source } => Error::NotInRun {
                given: format!("{context}: {given}"),
                source,
            },
            Error::Secure(e) => Error::Secure(e.context(context)),
            Error::Refused { .. } | Error::AgentsMissing { .. } => self,
            Error::Placement(m) => Error::Placement(format!("{context}: {m}")),
            Error::UnsafeFolder(m) => Error::UnsafeFolder(format!("{context}: {m}")),
            Error::Other(m) => Error::Other(format!("{context}: {m}")),
        }
    }
}

impl From<String> for Error {
    fn from(message: String) -> Error {
        Error::Other(message)
    }
}

impl From<&str> for Error {
    fn from(message: &str) -> Error {
        Error::Other(message.to_string())
    }
}

/// What is wrong with a secure run's certificate set, or with how the run would use it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SecureError {
    /// The set cannot be read, or is not one `mergebed certs` writes: no manifest, one that
    /// does not parse or is of another format, a router that cannot be, a file named outside
    /// the set's folder.
    #[error("{0}")]
    BadSet(String),
    /// The set has no certificate or key (or no PEM file) for an identity the process is.
    #[error("{0}")]
    MissingIdentity(String),
    /// The set is of another run, or its vehicles or plants are not the run's.
    #[error("{0}")]
    WrongRun(String),
    /// A link a secure run cannot have: not TLS, a name the router's certificates do not
    /// carry, listening without the router's certificate.
    #[error("{0}")]
    Link(String),
}

impl SecureError {
    /// `secure-bad-set`, `secure-missing-identity`, `secure-wrong-run` or `secure-link`.
    pub fn code(&self) -> &'static str {
        match self {
            SecureError::BadSet(_) => "secure-bad-set",
            SecureError::MissingIdentity(_) => "secure-missing-identity",
            SecureError::WrongRun(_) => "secure-wrong-run",
            SecureError::Link(_) => "secure-link",
        }
    }

    /// The same kind, with `context` in front.
    pub fn context(self, context: impl std::fmt::Display) -> SecureError {
        let with = |m: String| format!("{context}: {m}");
        match self {
            SecureError::BadSet(m) => SecureError::BadSet(with(m)),
            SecureError::MissingIdentity(m) => SecureError::MissingIdentity(with(m)),
            SecureError::WrongRun(m) => SecureError::WrongRun(with(m)),
            SecureError::Link(m) => SecureError::Link(with(m)),
        }
    }
}

/// Every code an [`Error`] can have but the agent's (those are `agent-` and a
/// [`Refusal::code`]), for docs/errors.md and its test.
pub const CODES: &[&str] = &[
    "scenario-unreadable",
    "scenario-invalid",
    "scenario-unsupported",
    "not-a-member",
    "not-its-vehicles",
    "secure-bad-set",
    "secure-missing-identity",
    "secure-wrong-run",
    "secure-link",
    "agents-missing",
    "bad-placement",
    "unsafe-folder",
];

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_common::scenario::ScenarioErrorKind;

    const DOC: &str = include_str!("../../docs/errors.md");

    /// One error of every kind (the match below fails to compile when a kind is added).
    fn one_of_each() -> Vec<Error> {
        let scenario = |kind| ScenarioError {
            kind,
            field: "limits.u_min".into(),
            message: "x".into(),
        };
        let all = vec![
            Error::scenario("f", scenario(ScenarioErrorKind::Unreadable)),
            Error::scenario("f", scenario(ScenarioErrorKind::Invalid)),
            Error::scenario("f", scenario(ScenarioErrorKind::Unsupported)),
            Error::not_in_run(
                "--id 6",
                NotInRun::NoSuchVehicle {
                    vehicle: 6,
                    scenario: "s".into(),
                    count: 5,
                },
            ),
            Error::not_in_run(
                "--id 1",
                NotInRun::NoSuchPlant {
                    plant: 1,
                    plants: 1,
                },
            ),
            Error::not_in_run(
                "--vehicles",
                NotInRun::NotItsVehicles {
                    plant: 0,
                    would: vec![1],
                    granted: vec![2],
                },
            ),
            SecureError::BadSet("x".into()).into(),
            SecureError::MissingIdentity("x".into()).into(),
            SecureError::WrongRun("x".into()).into(),
            SecureError::Link("x".into()).into(),
            Error::Refused {
                host: "b".into(),
                code: Refusal::Busy,
                reason: "x".into(),
            },
            Error::AgentsMissing {
                hosts: vec!["b".into()],
                within_s: 1.0,
            },
            Error::Placement("x".into()),
            Error::UnsafeFolder("x".into()),
            Error::Other("x".into()),
        ];
        for e in &all {
            match e {
                Error::Scenario { .. }
                | Error::NotInRun { .. }
                | Error::Secure(_)
                | Error::Refused { .. }
                | Error::AgentsMissing { .. }
                | Error::Placement(_)
                | Error::UnsafeFolder(_)
                | Error::Other(_) => {}
            }
        }
        all
    }

    #[test]
    fn every_code_is_listed_and_documented_and_every_documented_code_is_one() {
        let mut codes: Vec<String> = one_of_each().iter().filter_map(Error::code).collect();
        codes.dedup();
        let agent: Vec<String> = Refusal::ALL.iter().map(|r| r.code().to_string()).collect();
        for c in &codes {
            assert!(
                CODES.contains(&c.as_str()) || c.starts_with("agent-"),
                "{c} is not in CODES"
            );
        }
        for c in CODES {
            assert!(
                codes.iter().any(|k| k == c),
                "{c} in CODES, but no error has it"
            );
        }
        // The tables' first column: every code once, nothing else.
        let documented: Vec<&str> = DOC
            .lines()
            .filter_map(|l| l.strip_prefix("| `")?.split_once("` |"))
            .map(|(code, _)| code)
            .collect();
        for c in CODES
            .iter()
            .copied()
            .chain(agent.iter().map(String::as_str))
        {
            assert!(documented.contains(&c), "{c} is not in docs/errors.md");
        }
        for d in &documented {
            let known =
                CODES.contains(d) || agent.iter().any(|a| a == d) || *d == "agent-<refusal>";
            assert!(known, "docs/errors.md lists {d}, which no error has");
        }
    }

    #[test]
    fn context_keeps_the_kind_and_its_code() {
        for e in one_of_each() {
            let code = e.code();
            let with = e.clone().context("--secure /x");
            assert_eq!(with.code(), code, "{e}");
            if !matches!(e, Error::Refused { .. } | Error::AgentsMissing { .. }) {
                assert!(with.to_string().starts_with("--secure /x: "), "{with}");
            }
        }
    }
}
