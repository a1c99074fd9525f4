//! A role process's command line, one for the launcher and the host agents: the launcher starts
//! its own children and an agent those of its host from the same [`RoleArgs`]
//! ([`RoleArgs::to_args`]) and the same [`ProcessLine`] of each [`Process`], so a process reads the
//! same words wherever it runs. Also where each process records, where children connect, and
//! how a child is started and stopped.

use mergebed_protocol::host::Process;
use mergebed_protocol::keys::Member;
use mergebed_protocol::members::FileName;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;
use tokio::process::Command;

#[cfg(doc)]
use crate::roles::RoleArgs;

/// How long a stopped process has, after SIGTERM, to write its figures before SIGKILL.
pub const STOP_GRACE: Duration = Duration::from_secs(5);

/// Where a member's recording is, in a recordings folder (as the launcher names them).
pub fn recording_file(dir: &Path, member: Member) -> PathBuf {
    dir.join(format!("{}.mcap", FileName(member)))
}

/// Where the children connect: the launcher's listen endpoints, with wildcard hosts made local.
pub fn child_endpoints(listen: &[String]) -> Vec<String> {
    listen
        .iter()
        .map(|e| e.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]"))
        .collect()
}

/// How a [`Process`] of a host request becomes a `mergebed` command line.
pub trait ProcessLine {
    /// Where it records in the recordings folder `dir`.
    fn recording(&self, dir: &Path) -> PathBuf;
    /// The `mergebed` subcommand and its own arguments.
    fn command(&self) -> (&'static str, Vec<String>);
    /// Its command line after the program.
    fn argv(&self, args: &[String], recordings: Option<&Path>) -> Vec<String>;
    /// The command that starts it.
    fn start_command(
        &self,
        exe: &Path,
        args: &[String],
        recordings: Option<&Path>,
        stderr: Stdio,
    ) -> Command;
}

impl ProcessLine for Process {
    /// Where it records in the recordings folder `dir`: its member's file; a `vehicles` process
    /// records each vehicle into its own through the {id} path.
    fn recording(&self, dir: &Path) -> PathBuf {
        match self {
            Process::Vehicles { .. } => {
                dir.join(format!("vehicle-{}.mcap", crate::roles::RECORD_ID))
            }
            other => recording_file(dir, other.members()[0]),
        }
    }

    /// The `mergebed` subcommand and its own arguments.
    fn command(&self) -> (&'static str, Vec<String>) {
        match self {
            Process::Coordinator => ("coordinator", vec![]),
            Process::Plant { id, vehicles } => {
                let mut own = vec!["--id".into(), id.to_string()];
                if let Some(v) = vehicles {
                    let mut v = v.clone();
                    v.sort_unstable();
                    own.push("--vehicles".into());
                    own.push(
                        v.iter()
                            .map(|v| v.to_string())
                            .collect::<Vec<_>>()
                            .join(","),
                    );
                }
                ("plant", own)
            }
            Process::Vehicle { id } => ("vehicle", vec!["--id".into(), id.to_string()]),
            Process::Vehicles { ids } => {
                let mut ids = ids.clone();
                ids.sort_unstable();
                (
                    "vehicles",
                    vec!["--ids".into(), crate::args::ids_text(&ids)],
                )
            }
        }
    }

    /// Its command line after the program: `<subcommand> <args> <its own> [--record FILE
    /// --record-bare]` (recording into `recordings` when given). A role the launcher runs inside
    /// itself is parsed from the same words.
    fn argv(&self, args: &[String], recordings: Option<&Path>) -> Vec<String> {
        let (sub, own) = self.command();
        let mut argv = vec![sub.to_string()];
        argv.extend(args.iter().cloned());
        argv.extend(own);
        if let Some(dir) = recordings {
            argv.push("--record".into());
            argv.push(self.recording(dir).display().to_string());
            argv.push("--record-bare".into());
        }
        argv
    }

    /// The command that starts it: `exe` with [`ProcessLine::argv`] ([`child_command`]).
    fn start_command(
        &self,
        exe: &Path,
        args: &[String],
        recordings: Option<&Path>,
        stderr: Stdio,
    ) -> Command {
        child_command(exe, &self.argv(args, recordings), stderr)
    }
}

/// A `mergebed` child process with arguments `argv`: stdin and stdout closed, and told to stop
/// (SIGTERM: it writes what it measured and exits) if its parent dies, even by SIGKILL,
/// instead of running on as an orphan.
pub fn child_command(exe: &Path, argv: &[String], stderr: Stdio) -> Command {
    let mut cmd = Command::new(exe);
    cmd.args(argv);
    crate::threads::for_child(&mut cmd);
    cmd.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr)
        .kill_on_drop(true);
    // SAFETY: prctl(2) only sets an attribute of the child being started; no allocation or
    // lock is touched between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) == -1 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd
}
