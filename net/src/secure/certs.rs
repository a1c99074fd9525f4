//! `mergebed certs`: a run's certificate set. A fresh CA for the run signs one certificate per
//! identity ([`Policy::identities`]), the identity in the common name; the set is written to a
//! folder with a manifest that records the run it is for and who owns which vehicle, so that
//! every process derives the same access rules from it.
//!
//! Layout of the folder:
//! - `ca.pem`: the run CA's certificate, the only trust anchor of the run;
//! - `<identity>.pem`, `<identity>.key` (mode 0600): each identity's certificate and PKCS#8 key;
//! - `access-control.json`: the router's rules, generated from the manifest (for reading, or for
//!   a plain `zenohd` router's `access_control`);
//! - `manifest.json`: written last, so a folder without it is not a set.
//!
//! The CA's private key is never written: nobody can issue another identity for the run, and
//! a run folder holds nothing that could. A new participant means a new set.
//!
//! A set names its one router ([`Manifest::router`]: `launcher` unless `mergebed certs --router`
//! says `coordinator` or `host-<name>`). Only that identity's certificate is a TLS server
//! certificate (extended key usage serverAuth, with the router's host names, `router_names`, as
//! subject alternative names); every other certificate, the other router-capable identities'
//! included, is a client certificate only (no name, clientAuth). A client checks the router
//! against the run's CA and the name it connects to, so the one server certificate the CA ever
//! signed is the only one it accepts: nobody holding a host's, a vehicle's, a plant's or the
//! monitor's key can pose as the router (an agent that received the keys of the processes it
//! starts, or a machine that holds only its agent's files, included).

use super::policy::{Identity, Policy};
use crate::error::SecureError;
use crate::workdir::write_new;
use mergebed_protocol::VehicleId;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose as Eku, IsCa, Issuer,
    KeyPair, KeyUsagePurpose as Ku,
};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use time::{Duration, OffsetDateTime};

/// The manifest's format version.
/// Format 1 gave every router-capable identity a server certificate; 2 gives the set's router
/// only, and a set of format 1 is refused (make a new one).
pub const FORMAT: u32 = 2;
pub const MANIFEST: &str = "manifest.json";
pub const CA: &str = "ca.pem";
pub const RULES: &str = "access-control.json";

/// The names a local router is reached by. The launcher's children connect to 127.0.0.1.
pub fn default_router_names() -> Vec<String> {
    let mut names: Vec<String> = vec!["127.0.0.1".into(), "localhost".into(), "::1".into()];
    if let Some(h) = hostname() {
        if !names.contains(&h) {
            names.push(h);
        }
    }
    names
}

fn hostname() -> Option<String> {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most buf.len() bytes into the buffer we own.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    if rc != 0 {
        return None;
    }
    let end = buf.iter().position(|b| *b == 0).unwrap_or(buf.len());
    let name = std::str::from_utf8(&buf[..end]).ok()?.to_string();
    let ok = !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '.');
    ok.then_some(name)
}

/// One identity's files, relative to the set's folder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct IdentityFiles {
    pub name: String,
    pub cert: String,
    pub key: String,
    /// A TLS server certificate too: the set's router (exactly one identity).
    pub router: bool,
}

/// `manifest.json`: what the set is for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: u32,
    pub run_id: String,
    pub ca: String,
    pub vehicles: Vec<VehicleId>,
    /// `plants[p]`: the vehicles plant `p` owns.
    pub plants: Vec<Vec<VehicleId>>,
    pub hosts: Vec<String>,
    /// The identity that serves as the run's router, the only one whose certificate can serve
    /// TLS.
    pub router: String,
    /// The subject alternative names of the router certificates: a client may connect to
    /// `tls/<name>:<port>` for these names only.
    pub router_names: Vec<String>,
    /// Validity of every certificate (RFC 3339).
    pub not_before: String,
    pub not_after: String,
    pub identities: Vec<IdentityFiles>,
}

impl Manifest {
    /// Reads `dir/manifest.json`; every error names the file.
    pub fn read(dir: &Path) -> Result<Manifest, SecureError> {
        Manifest::read_text(dir).map_err(SecureError::BadSet)
    }

    fn read_text(dir: &Path) -> Result<Manifest, String> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            format!(
                "{}: {e} (make a certificate set with `mergebed certs`)",
                path.display()
            )
        })?;
        let m: Manifest =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        if m.format != FORMAT {
            return Err(format!(
                "{}: format {}, this build reads {FORMAT} (a set of format 1 let every agent's \
                 certificate serve as the router): make a new set with `mergebed certs`",
                path.display(),
                m.format
            ));
        }
        m.policy().map_err(|e| format!("{}: {e}", path.display()))?;
        m.router_identity()
            .map_err(|e| format!("{}: {e}", path.display()))?;
        m.files_inside()
            .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(m)
    }

    /// Every file the manifest names is a plain file name of the set's own folder. A name that
    /// would leave it (a path, an absolute one, `..`) is a planted set, not one `mergebed certs`
    /// wrote: it could point a role at another run's key, or at a file of the user's it should
    /// never read.
    fn files_inside(&self) -> Result<(), String> {
        let names = std::iter::once(("ca", &self.ca)).chain(
            self.identities
                .iter()
                .flat_map(|f| [("cert", &f.cert), ("key", &f.key)]),
        );
        for (field, name) in names {
            let plain =
                !name.is_empty() && name != "." && name != ".." && !name.contains(['/', '\\']);
            if !plain {
                return Err(format!(
                    "{field} {name:?} is not a file name of the set's folder"
                ));
            }
        }
        Ok(())
    }

    /// The set's router, checked: a router-capable identity of the run, and the one identity
    /// whose certificate the manifest records as a server certificate.
    pub fn router_identity(&self) -> Result<Identity, String> {
        let router = Identity::parse(&self.router)?;
        check_router(&self.policy()?, &router)?;
        let servers: Vec<&str> = self
            .identities
            .iter()
            .filter(|f| f.router)
            .map(|f| f.name.as_str())
            .collect();
        if servers != [self.router.as_str()] {
            return Err(format!(
                "the router is {}, but the server certificates are those of [{}]",
                self.router,
                servers.join(", ")
            ));
        }
        Ok(router)
    }

    /// The run's policy, as the manifest records it.
    pub fn policy(&self) -> Result<Policy, String> {
        Policy::new(
            &self.run_id,
            &self.vehicles,
            self.plants.clone(),
            &self.hosts,
        )
    }

    pub fn files(&self, identity: &Identity) -> Option<&IdentityFiles> {
        let name = identity.name();
        self.identities.iter().find(|f| f.name == name)
    }
}

fn validity(p: &mut CertificateParams, now: OffsetDateTime, days: u32) {
    // An hour of slack for clocks a little behind this machine's.
    p.not_before = now - Duration::hours(1);
    p.not_after = now + Duration::days(i64::from(days));
}

fn rfc3339(t: OffsetDateTime) -> String {
    t.format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_else(|_| t.to_string())
}

/// Checks that `router` may be the router of a run of `policy`.
pub fn check_router(policy: &Policy, router: &Identity) -> Result<(), String> {
    if !router.can_route() {
        return Err(format!(
            "{router} cannot be the run's router: only launcher, coordinator or host-<name> can"
        ));
    }
    if !policy.has(router) {
        return Err(format!(
            "the router {router} is not an identity of this set (give the host with --hosts)"
        ));
    }
    Ok(())
}

/// Issues a set for `policy` into `out`, which must not exist or be empty. `router` is the one
/// identity whose certificate can serve TLS, with `router_names`; every certificate is valid
/// for `days` days from now.
pub fn issue(
    policy: &Policy,
    router: &Identity,
    router_names: &[String],
    days: u32,
    out: &Path,
) -> Result<Manifest, String> {
    check_router(policy, router)?;
    if days == 0 {
        return Err("--days must be at least 1".into());
    }
    if router_names.is_empty() {
        return Err("the router certificates need at least one host name".into());
    }
    if let Ok(mut entries) = std::fs::read_dir(out) {
        if entries.next().is_some() {
            return Err(format!(
                "{} is not empty: a certificate set goes into a new folder",
                out.display()
            ));
        }
    }
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let fail = |e: rcgen::Error| format!("cannot make a certificate: {e}");
    let now = OffsetDateTime::now_utc();

    let mut ca = CertificateParams::new(Vec::<String>::new()).map_err(fail)?;
    ca.distinguished_name.push(
        DnType::CommonName,
        format!("mergebed run CA {}", policy.run_id()),
    );
    // It signs leaves only, never another CA.
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![Ku::KeyCertSign, Ku::CrlSign, Ku::DigitalSignature];
    validity(&mut ca, now, days);
    let ca_key = KeyPair::generate().map_err(fail)?;
    let ca_cert = ca.self_signed(&ca_key).map_err(fail)?;
    write_new(&out.join(CA), ca_cert.pem().as_bytes(), 0o644)?;
    let issuer = Issuer::new(ca, ca_key);

    let mut files = Vec::new();
    for identity in policy.identities() {
        let name = identity.name();
        let is_router = identity == *router;
        let sans: Vec<String> = match (&identity, is_router) {
            (Identity::Host(h), true) => {
                let mut s = router_names.to_vec();
                if !s.contains(h) {
                    s.push(h.clone());
                }
                s
            }
            (_, true) => router_names.to_vec(),
            (_, false) => Vec::new(),
        };
        let mut p = CertificateParams::new(sans)
            .map_err(|e| format!("router name: {e} (in {router_names:?})"))?;
        p.distinguished_name.push(DnType::CommonName, name.as_str());
        p.is_ca = IsCa::ExplicitNoCa;
        p.key_usages = vec![Ku::DigitalSignature];
        p.extended_key_usages = if is_router {
            vec![Eku::ServerAuth, Eku::ClientAuth]
        } else {
            vec![Eku::ClientAuth]
        };
        p.use_authority_key_identifier_extension = true;
        validity(&mut p, now, days);
        let key = KeyPair::generate().map_err(fail)?;
        let cert = p.signed_by(&key, &issuer).map_err(fail)?;
        let f = IdentityFiles {
            cert: format!("{name}.pem"),
            key: format!("{name}.key"),
            name,
            router: is_router,
        };
        write_new(&out.join(&f.cert), cert.pem().as_bytes(), 0o644)?;
        write_new(&out.join(&f.key), key.serialize_pem().as_bytes(), 0o600)?;
        files.push(f);
    }
    let rules = serde_json::to_string_pretty(&policy.access_control()).expect("json") + "\n";
    write_new(&out.join(RULES), rules.as_bytes(), 0o644)?;
    let manifest = Manifest {
        format: FORMAT,
        run_id: policy.run_id().to_string(),
        ca: CA.into(),
        vehicles: policy.vehicles().to_vec(),
        plants: policy.plant_lists().to_vec(),
        hosts: policy.hosts().to_vec(),
        router: router.name(),
        router_names: router_names.to_vec(),
        not_before: rfc3339(now - Duration::hours(1)),
        not_after: rfc3339(now + Duration::days(i64::from(days))),
        identities: files,
    };
    let json = serde_json::to_string_pretty(&manifest).expect("json") + "\n";
    write_new(&out.join(MANIFEST), json.as_bytes(), 0o644)?;
    Ok(manifest)
}

/// The absolute form of a set's folder (zenoh reads the files relative to its working folder).
pub fn absolute(dir: &Path) -> Result<PathBuf, String> {
    std::fs::canonicalize(dir).map_err(|e| format!("{}: {e}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(label: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "mergebed-certs-{label}-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_set_has_every_identity_private_keys_and_a_manifest_that_reads_back() {
        let dir = temp("set");
        let policy = Policy::split("r1", &[1, 2, 3], 2, &[], &["b".into()]).unwrap();
        let m = issue(&policy, &Identity::Launcher, &["127.0.0.1".into()], 3, &dir).unwrap();
        assert_eq!(Manifest::read(&dir).unwrap(), m);
        assert_eq!(m.policy().unwrap(), policy);
        assert_eq!(m.router_identity().unwrap(), Identity::Launcher);
        assert_eq!(m.identities.len(), policy.identities().len());
        for id in policy.identities() {
            let f = m.files(&id).unwrap();
            // Only the set's router holds a server certificate: not the coordinator, not b.
            assert_eq!(f.router, id == Identity::Launcher, "{id}");
            let pem = std::fs::read_to_string(dir.join(&f.cert)).unwrap();
            assert!(pem.starts_with("-----BEGIN CERTIFICATE-----"));
            let key = dir.join(&f.key);
            assert!(std::fs::read_to_string(&key)
                .unwrap()
                .contains("BEGIN PRIVATE KEY"));
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&key).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "{}", key.display());
        }
        // Nothing that could sign another certificate is left behind.
        for e in std::fs::read_dir(&dir).unwrap() {
            let name = e.unwrap().file_name().into_string().unwrap();
            assert!(!name.starts_with("ca.") || name == "ca.pem", "{name}");
        }
        // A second set never lands on top of the first.
        assert!(
            issue(&policy, &Identity::Launcher, &["127.0.0.1".into()], 3, &dir)
                .unwrap_err()
                .contains("not empty")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_set_has_one_router_of_the_runs_router_capable_identities() {
        let policy = Policy::split("r2", &[1, 2], 1, &[], &["b".into(), "c".into()]).unwrap();
        let dir = temp("router-b");
        let host_b = Identity::Host("b".into());
        let m = issue(&policy, &host_b, &["10.0.0.2".into()], 1, &dir).unwrap();
        assert_eq!(m.router, "host-b");
        let servers: Vec<&str> = m
            .identities
            .iter()
            .filter(|f| f.router)
            .map(|f| f.name.as_str())
            .collect();
        assert_eq!(servers, ["host-b"]);
        assert_eq!(Manifest::read(&dir).unwrap().router_identity(), Ok(host_b));

        // A manifest edited to name another router, or a second server, is refused.
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(
            &path,
            text.replace("\"router\": \"host-b\"", "\"router\": \"host-c\""),
        )
        .unwrap();
        let e = Manifest::read(&dir).unwrap_err();
        assert_eq!(e.code(), "secure-bad-set");
        assert!(e.to_string().contains("the router is host-c"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();

        for (bad, why) in [
            (Identity::Vehicle(1), "cannot be the run's router"),
            (Identity::Monitor, "cannot be the run's router"),
            (Identity::Host("d".into()), "not an identity of this set"),
        ] {
            let dir = temp("router-bad");
            let e = issue(&policy, &bad, &["127.0.0.1".into()], 1, &dir).unwrap_err();
            assert!(e.contains(why), "{bad}: {e}");
            assert!(!dir.join(MANIFEST).exists());
        }
    }

    #[test]
    fn a_bad_manifest_is_refused_naming_the_file() {
        let dir = temp("bad");
        std::fs::create_dir_all(&dir).unwrap();
        let e = Manifest::read(&dir).unwrap_err().to_string();
        assert!(
            e.contains("manifest.json") && e.contains("mergebed certs"),
            "{e}"
        );
        std::fs::write(dir.join(MANIFEST), "{\"format\": 1}").unwrap();
        let e = Manifest::read(&dir).unwrap_err();
        assert!(
            matches!(&e, SecureError::BadSet(m) if m.contains("manifest.json")),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_manifest_naming_files_outside_its_folder_is_refused() {
        let policy = Policy::split("r3", &[1], 1, &[], &[]).unwrap();
        let dir = temp("outside");
        issue(&policy, &Identity::Launcher, &["127.0.0.1".into()], 1, &dir).unwrap();
        let path = dir.join(MANIFEST);
        let good = std::fs::read_to_string(&path).unwrap();
        assert!(Manifest::read(&dir).is_ok());
        for (from, field) in [
            ("\"ca\": \"ca.pem\"", "ca"),
            ("\"cert\": \"vehicle-1.pem\"", "cert"),
            ("\"key\": \"vehicle-1.key\"", "key"),
        ] {
            assert!(good.contains(from), "{from} in {good}");
            let (name, _) = from.split_once(':').unwrap();
            for bad in ["../ca.pem", "/etc/passwd", "a/b", "..", "", "a\\\\b"] {
                let planted = good.replace(from, &format!("{name}: \"{bad}\""));
                std::fs::write(&path, planted).unwrap();
                let e = Manifest::read(&dir).unwrap_err();
                assert_eq!(e.code(), "secure-bad-set");
                let e = e.to_string();
                assert!(
                    e.contains("manifest.json")
                        && e.contains(field)
                        && e.contains("not a file name"),
                    "{field} = {bad:?}: {e}"
                );
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
