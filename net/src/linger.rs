//! The SO_LINGER of zenoh's TCP and TLS links, checked before any session opens.
//!
//! zenoh fixes it at compile time (`TCP_LINGER_TIMEOUT`, `TLS_LINGER_TIMEOUT`); mergebed's
//! vendored links default it to 0 (vendor/LINGER.md says why). The build's environment can
//! still override it, so every session is opened only after [`check`] has read the values in
//! force.

/// The linger, s, that zenoh's TCP and TLS links give their sockets in this build.
pub fn in_force() -> (i32, i32) {
    (
        *zenoh_link_tcp::TCP_LINGER_TIMEOUT,
        *zenoh_link_tls::TLS_LINGER_TIMEOUT,
    )
}

/// Refuses a build whose links linger: with a linger, a cut link stalls the router's receive
/// threads and vehicles behind it are found lost a lease late.
pub fn check() -> Result<(), String> {
    match in_force() {
        (0, 0) => Ok(()),
        (tcp, tls) => Err(format!(
            "this mergebed was built with zenoh link lingers of {tcp} s (TCP) and {tls} s (TLS); \
             it needs 0 for both (a lingering close blocks the router on a cut link): rebuild \
             without TCP_LINGER_TIMEOUT / TLS_LINGER_TIMEOUT in the environment \
             (vendor/LINGER.md)"
        )),
    }
}

/// The SO_LINGER of each socket this process holds that has one set: `(fd, seconds)` (what
/// the test reads off a real link).
#[cfg(test)]
fn lingering_sockets() -> Vec<(i32, i32)> {
    let Ok(entries) = std::fs::read_dir("/proc/self/fd") else {
        return vec![];
    };
    let mut found = Vec::new();
    for entry in entries.flatten() {
        let is_socket = std::fs::read_link(entry.path())
            .is_ok_and(|target| target.to_string_lossy().starts_with("socket:"));
        let Some(fd) = entry
            .file_name()
            .to_str()
            .and_then(|n| n.parse::<i32>().ok())
        else {
            continue;
        };
        if !is_socket {
            continue;
        }
        let mut value = libc::linger {
            l_onoff: 0,
            l_linger: 0,
        };
        let mut len = std::mem::size_of::<libc::linger>() as libc::socklen_t;
        // SAFETY: getsockopt writes at most `len` bytes into `value`, which we own; a descriptor
        // closed meanwhile only makes the call fail.
        let rc = unsafe {
            libc::getsockopt(
                fd,
                libc::SOL_SOCKET,
                libc::SO_LINGER,
                (&mut value as *mut libc::linger).cast(),
                &mut len,
            )
        };
        if rc == 0 && value.l_onoff != 0 {
            found.push((fd, value.l_linger));
        }
    }
    found
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The vendored links are in this build, at 0, and a real zenoh TCP link's socket carries
    /// it: a router and a client on loopback, then the sockets of this process.
    #[test]
    fn zenoh_links_close_without_lingering() {
        assert_eq!(in_force(), (0, 0));
        check().unwrap();
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let port = crate::free_port().unwrap();
            let endpoint = format!("tcp/127.0.0.1:{port}");
            let router = crate::NetArgs {
                listen: vec![endpoint.clone()],
                ..Default::default()
            };
            let client = crate::NetArgs {
                connect: vec![endpoint],
                ..Default::default()
            };
            let r = crate::open_session(&router, None, 1.0).await.unwrap();
            let c = crate::open_session(&client, None, 1.0).await.unwrap();
            let t0 = std::time::Instant::now();
            let mut lingering = lingering_sockets();
            while lingering.len() < 2 && t0.elapsed() < std::time::Duration::from_secs(5) {
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                lingering = lingering_sockets();
            }
            // Both ends of the link: the client's socket and the one the router accepted.
            assert!(lingering.len() >= 2, "{lingering:?}");
            assert!(lingering.iter().all(|(_, s)| *s == 0), "{lingering:?}");
            c.close().await.unwrap();
            r.close().await.unwrap();
        });
    }
}
