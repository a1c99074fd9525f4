//! Secure runs (`--secure`): mutual TLS on every link and per-key access rules on the router,
//! both through zenoh's own TLS transport and access control (no crypto of ours).
//!
//! - [`certs`]: `mergebed certs`, a run's CA and one certificate per identity, with a manifest.
//! - [`policy`]: who may publish and subscribe to what, generated from the run's vehicles and
//!   plant ownership; pure, unit tested.
//! - [`denials`]: the router's refusals on stderr.
//! - [`Secure`] (here): one process's credentials, and the zenoh keys they set.
//!
//! Trust: the process that is the run's router enforces the rules on everyone else, and its own
//! session is not filtered. A set names that one identity (`launcher` by default, or the
//! `coordinator` or a `host-<name>` that listens: `mergebed certs --router`); its certificate
//! is the set's only server certificate, so a client that checks the run's CA and the router's
//! name accepts nobody else, and only that identity may listen.

pub mod certs;
pub mod denials;
pub mod policy;

pub use crate::error::SecureError;
use certs::Manifest;
use mergebed_run::spec::RunSpec;
pub use policy::{Identity, Policy};
use std::path::{Path, PathBuf};

/// One process's credentials for a secure run: a certificate set's CA, and one identity's
/// certificate and key from it. Only [`Secure::load`] makes one, and only when every file is
/// there, so a secure session cannot be opened without an identity, and every zenoh key that
/// secure mode needs is set from one place ([`Secure::configure`]).
#[derive(Debug, Clone)]
pub struct Secure {
    identity: Identity,
    dir: PathBuf,
    ca: PathBuf,
    cert: PathBuf,
    key: PathBuf,
    router: bool,
    manifest: Manifest,
    policy: Policy,
}

fn check_pem(path: &Path, marker: &str, what: &str) -> Result<(), SecureError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| SecureError::MissingIdentity(format!("{}: {e}", path.display())))?;
    if text.contains(marker) {
        Ok(())
    } else {
        Err(SecureError::MissingIdentity(format!(
            "{}: not a PEM {what}",
            path.display()
        )))
    }
}

/// The host part of a `tls/HOST:PORT` endpoint (`[...]` kept for IPv6 literals), without the
/// `#...`/`?...` options: the one parser of endpoints, for the names a set's router
/// certificates carry and for the check at connect alike.
pub fn endpoint_host(endpoint: &str) -> Option<&str> {
    let rest = endpoint.strip_prefix("tls/")?;
    let rest = rest.split(['#', '?']).next()?;
    let (host, port) = rest.rsplit_once(':')?;
    (!host.is_empty() && port.parse::<u16>().is_ok()).then_some(host)
}

/// The hosts a router listening on `listen` is reached by, for its certificates' names: each
/// TLS endpoint's host, except the wildcards (`0.0.0.0`, `[::]`), which name no address.
pub fn listened_names(listen: &[String]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for host in listen.iter().filter_map(|e| endpoint_host(e)) {
        if host != "0.0.0.0" && host != "[::]" && !names.iter().any(|n| n == host) {
            names.push(host.to_string());
        }
    }
    names
}

fn json(path: &Path) -> String {
    serde_json::to_string(&path.display().to_string()).expect("a string serializes")
}

impl Secure {
    /// Loads `identity`'s credentials from the certificate set in `dir`. Every error names the
    /// file or the identity that is missing.
    pub fn load(dir: &Path, identity: Identity) -> Result<Secure, SecureError> {
        let dir =
            certs::absolute(dir).map_err(|e| SecureError::BadSet(format!("--secure: {e}")))?;
        let manifest = Manifest::read(&dir)?;
        let policy = manifest.policy().map_err(SecureError::BadSet)?;
        let files = manifest.files(&identity).ok_or_else(|| {
            let names: Vec<&str> = manifest
                .identities
                .iter()
                .map(|f| f.name.as_str())
                .collect();
            SecureError::MissingIdentity(format!(
                "{}: no certificate for {identity} in this set (it has {})",
                dir.join(certs::MANIFEST).display(),
                names.join(", ")
            ))
        })?;
        let ca = dir.join(&manifest.ca);
        let cert = dir.join(&files.cert);
        let key = dir.join(&files.key);
        check_pem(&ca, "BEGIN CERTIFICATE", "certificate")?;
        check_pem(&cert, "BEGIN CERTIFICATE", "certificate")?;
        check_pem(&key, "PRIVATE KEY", "private key")?;
        Ok(Secure {
            router: files.router && manifest.router == identity.name(),
            identity,
            dir,
            ca,
            cert,
            key,
            manifest,
            policy,
        })
    }

    pub fn identity(&self) -> &Identity {
        &self.identity
    }

    /// `spec` as this set's run `run_id`: the set must be for that run, its vehicles and its
    /// plants, and it fixes which plant owns which vehicle (the coordinator enforces it, and a
    /// recording says so). What a launcher and every role process of a secure run check.
    pub fn fit(&self, run_id: &str, spec: &RunSpec) -> Result<RunSpec, SecureError> {
        let wrong =
            |e: String| SecureError::WrongRun(format!("--secure {}: {e}", self.dir.display()));
        self.policy
            .check_run(run_id, &spec.vehicles(), spec.plants())
            .map_err(wrong)?;
        spec.to_builder()
            .owners(Some(self.policy.plant_owners()))
            .build()
            .map_err(|e| wrong(e.to_string()))
    }

    /// The run's policy, from the set's manifest.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// The set's folder (absolute).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The set's manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Another identity's certificate and key, as PEM text from this set's folder: what a
    /// launcher hands a host agent for a process it starts.
    pub fn credential_of(&self, identity: &Identity) -> Result<(String, String), SecureError> {
        let files = self.manifest.files(identity).ok_or_else(|| {
            SecureError::MissingIdentity(format!(
                "{}: no certificate for {identity} in this set",
                self.dir.join(certs::MANIFEST).display()
            ))
        })?;
        let read = |name: &str| {
            let path =
                mergebed_protocol::names::join(&self.dir, name).map_err(SecureError::BadSet)?;
            std::fs::read_to_string(&path)
                .map_err(|e| SecureError::MissingIdentity(format!("{}: {e}", path.display())))
        };
        Ok((read(&files.cert)?, read(&files.key)?))
    }

    /// Sets every TLS key on `config` for a session that listens on `listen` and connects to
    /// `connect`: TLS is the only link protocol, both ends present a certificate of the run's
    /// CA, clients check the router's name, and a listening (router) session gets the run's
    /// access rules and prints what it refuses.
    pub fn configure(
        &self,
        config: &mut zenoh::Config,
        listen: &[String],
        connect: &[String],
    ) -> Result<(), crate::Error> {
        self.check_links(listen, connect)
            .map_err(SecureError::Link)?;
        Ok(self.set_keys(config, !listen.is_empty())?)
    }

    /// Every link of the session is one a secure run can have.
    fn check_links(&self, listen: &[String], connect: &[String]) -> Result<(), String> {
        for e in listen.iter().chain(connect) {
            let Some(host) = endpoint_host(e) else {
                return Err(format!(
                    "--secure: `{e}` is not a TLS endpoint; every link of a secure run is \
                     tls/HOST:PORT"
                ));
            };
            if host.starts_with('[') {
                return Err(format!(
                    "--secure: `{e}`: zenoh 1.10 cannot check a router's name given as an \
                     IPv6 literal; use an IPv4 address or a host name"
                ));
            }
        }
        for e in connect {
            let host = endpoint_host(e).expect("checked above");
            if !self.manifest.router_names.iter().any(|n| n == host) {
                return Err(format!(
                    "--secure: `{e}`: the router certificates of {} are valid for {} only; \
                     issue the set with `mergebed certs --san {host}`",
                    self.dir.display(),
                    self.manifest.router_names.join(", ")
                ));
            }
        }
        if !listen.is_empty() && !self.router {
            return Err(format!(
                "--secure: {} cannot listen: the router of the set in {} is {}, the only \
                 identity whose certificate can serve TLS (connect to it instead, or make a set \
                 for a run that {} routes with `mergebed certs --router {}`)",
                self.identity,
                self.dir.display(),
                self.manifest.router,
                self.identity,
                self.identity
            ));
        }
        Ok(())
    }

    /// The zenoh keys of a secure session (`listens`: a router's too).
    fn set_keys(&self, config: &mut zenoh::Config, listens: bool) -> Result<(), String> {
        let set = crate::session::set_key;
        let tls = "transport/link/tls";
        set(config, "transport/link/protocols", r#"["tls"]"#)?;
        set(
            config,
            &format!("{tls}/root_ca_certificate"),
            &json(&self.ca),
        )?;
        set(config, &format!("{tls}/enable_mtls"), "true")?;
        set(config, &format!("{tls}/verify_name_on_connect"), "true")?;
        set(config, &format!("{tls}/close_link_on_expiration"), "true")?;
        set(
            config,
            &format!("{tls}/connect_certificate"),
            &json(&self.cert),
        )?;
        set(
            config,
            &format!("{tls}/connect_private_key"),
            &json(&self.key),
        )?;
        if listens {
            set(
                config,
                &format!("{tls}/listen_certificate"),
                &json(&self.cert),
            )?;
            set(
                config,
                &format!("{tls}/listen_private_key"),
                &json(&self.key),
            )?;
            let acl = self.policy.access_control().to_string();
            set(config, "access_control", &acl)?;
            denials::install();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listen_endpoints_name_their_hosts_without_options_or_wildcards() {
        let listen = [
            "tls/0.0.0.0:7447".to_string(),
            "tls/[::]:7447".into(),
            "tls/10.0.0.9:7447#iface=eth0".into(),
            "tls/robot.lab:7448?x=a:b".into(),
            "tcp/192.168.1.2:7447".into(),
        ];
        assert_eq!(
            listened_names(&listen),
            vec!["10.0.0.9".to_string(), "robot.lab".into()]
        );
    }

    #[test]
    fn endpoints_must_be_tls_with_a_host_and_port() {
        assert_eq!(endpoint_host("tls/127.0.0.1:7447"), Some("127.0.0.1"));
        assert_eq!(endpoint_host("tls/robot.lab:7447#x=1"), Some("robot.lab"));
        assert_eq!(endpoint_host("tls/[::1]:7447"), Some("[::1]"));
        assert_eq!(endpoint_host("tcp/127.0.0.1:7447"), None);
        assert_eq!(endpoint_host("tls/127.0.0.1"), None);
        assert_eq!(endpoint_host("tls/:7447"), None);
    }

    #[test]
    fn a_set_loads_only_with_every_file_and_configures_only_tls() {
        let dir = std::env::temp_dir().join(format!("mergebed-secure-load-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let policy = Policy::split("r", &[1, 2], 1, &[], &[]).unwrap();
        certs::issue(&policy, &Identity::Launcher, &["127.0.0.1".into()], 1, &dir).unwrap();

        let v1 = Secure::load(&dir, Identity::Vehicle(1)).unwrap();
        let mut c = zenoh::Config::default();
        v1.configure(&mut c, &[], &["tls/127.0.0.1:7447".into()])
            .unwrap();
        let e = v1
            .configure(&mut c, &["tls/127.0.0.1:7447".into()], &[])
            .unwrap_err();
        assert_eq!(e.code().as_deref(), Some("secure-link"));
        assert!(e.to_string().contains("cannot listen"), "{e}");
        for bad in ["tcp/127.0.0.1:7447", "tls/[::1]:7447", "tls/10.0.0.9:7447"] {
            assert!(v1.configure(&mut c, &[], &[bad.into()]).is_err(), "{bad}");
        }
        // Direct links would skip the router that enforces the rules.
        let direct = crate::NetArgs {
            connect: vec!["tls/127.0.0.1:7447".into()],
            direct: true,
            ..crate::NetArgs::default()
        };
        let e = crate::session_config(&direct, Some(&v1), 1.0).unwrap_err();
        assert_eq!(e.code().as_deref(), Some("secure-link"), "{e}");
        let l = Secure::load(&dir, Identity::Launcher).unwrap();
        l.configure(
            &mut zenoh::Config::default(),
            &["tls/0.0.0.0:7447".into()],
            &[],
        )
        .unwrap();
        // The coordinator could route a run, but this set's router is the launcher.
        let c = Secure::load(&dir, Identity::Coordinator).unwrap();
        let e = c
            .configure(
                &mut zenoh::Config::default(),
                &["tls/0.0.0.0:7447".into()],
                &[],
            )
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("the router of the set") && e.contains("is launcher"),
            "{e}"
        );

        let missing = |e: SecureError, file: &str| {
            assert!(
                matches!(&e, SecureError::MissingIdentity(m) if m.contains(file)),
                "{file}: {e}"
            )
        };
        missing(
            Secure::load(&dir, Identity::Vehicle(9)).unwrap_err(),
            "no certificate for vehicle-9",
        );
        std::fs::remove_file(dir.join("vehicle-2.key")).unwrap();
        missing(
            Secure::load(&dir, Identity::Vehicle(2)).unwrap_err(),
            "vehicle-2.key",
        );
        std::fs::remove_file(dir.join("ca.pem")).unwrap();
        missing(
            Secure::load(&dir, Identity::Vehicle(1)).unwrap_err(),
            "ca.pem",
        );
        let e = Secure::load(&dir.join("nope"), Identity::Vehicle(1)).unwrap_err();
        assert!(
            matches!(&e, SecureError::BadSet(m) if m.contains("nope")),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
