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
    fn every_code_is_documented_and_every_documented_code_is_one() {
        let mut codes: Vec<String> = one_of_each().iter().filter_map(Error::code).collect();
        codes.extend(Refusal::ALL.iter().map(|r| r.code().to_string()));
        // The tables' first column: every code, nothing else.
        let documented: Vec<&str> = DOC
            .lines()
            .filter_map(|l| l.strip_prefix("| `")?.split_once("` |"))
            .map(|(code, _)| code)
            .collect();
        for c in codes.iter().filter(|c| !c.starts_with("agent-")) {
            assert!(
                documented.contains(&c.as_str()),
                "{c} is not in docs/errors.md"
            );
        }
        for d in &documented {
            assert!(
                codes.iter().any(|c| c == d) || *d == "agent-<refusal>",
                "docs/errors.md lists {d}, which no error has"
            );
        }
    }
}
