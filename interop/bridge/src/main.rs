//! A host for Eclipse's ROS 2 plugin, standing in for the zenoh-bridge-ros2dds binary (which is
//! not on crates.io). It takes the bridge's options that mergebed's interop test needs, with the
//! bridge's meanings, and sets what the bridge always sets: timestamps on publications (the
//! plugin's publication caches need them), the admin space, and plugin loading.
//!
//! Options:
//!   -n, --namespace NS    the plugin's `namespace` (the bridge's `--namespace`)
//!   -d, --domain ID       the DDS domain (default: the plugin's, ROS_DOMAIN_ID or 0)
//!   -l, --listen EP       a Zenoh endpoint to listen on (repeatable)
//!   -e, --connect EP      a Zenoh endpoint to connect to (repeatable)
//!   -m, --mode MODE       router (the bridge's default), peer or client
//!       --no-multicast-scouting
//! Unknown options are refused, so a test never runs with an option it believes was taken.

use std::process::ExitCode;

use zenoh::internal::{plugins::PluginsManager, runtime::RuntimeBuilder};
use zenoh::Config;
use zenoh_plugin_trait::Plugin;

struct Args {
    namespace: Option<String>,
    domain: Option<u32>,
    listen: Vec<String>,
    connect: Vec<String>,
    mode: String,
    multicast_scouting: bool,
}

fn parse(mut argv: impl Iterator<Item = String>) -> Result<Args, String> {
    let mut args = Args {
        namespace: None,
        domain: None,
        listen: Vec::new(),
        connect: Vec::new(),
        mode: "router".into(),
        multicast_scouting: true,
    };
    while let Some(flag) = argv.next() {
        let mut value = |name: &str| {
            argv.next()
                .ok_or_else(|| format!("option {name} needs a value"))
        };
        match flag.as_str() {
            "-n" | "--namespace" => args.namespace = Some(value(&flag)?),
            "-d" | "--domain" => {
                let v = value(&flag)?;
                args.domain = Some(
                    v.parse()
                        .map_err(|_| format!("--domain {v:?}: not a DDS domain number"))?,
                );
            }
            "-l" | "--listen" => args.listen.push(value(&flag)?),
            "-e" | "--connect" => args.connect.push(value(&flag)?),
            "-m" | "--mode" => args.mode = value(&flag)?,
            "--no-multicast-scouting" => args.multicast_scouting = false,
            "-V" | "--version" => {
                println!(
                    "zenoh-bridge-ros2dds (mergebed interop host) plugin {}",
                    zenoh_plugin_ros2dds::ROS2Plugin::PLUGIN_LONG_VERSION
                );
                std::process::exit(0);
            }
            other => return Err(format!("unknown option {other:?}")),
        }
    }
    Ok(args)
}

/// The Zenoh configuration the bridge would build from the same options.
fn config(args: &Args) -> Result<Config, String> {
    let json = |v: &dyn ToJson| v.to_json();
    let mut entries: Vec<(&str, String)> = vec![
        ("mode", json(&args.mode)),
        (
            "scouting/multicast/enabled",
            args.multicast_scouting.to_string(),
        ),
        // As the bridge: publications carry timestamps (a TRANSIENT_LOCAL topic's publication
        // cache needs them), the admin space is on, and plugins may be loaded.
        ("timestamping/enabled", "true".into()),
        ("adminspace/enabled", "true".into()),
        ("plugins_loading/enabled", "true".into()),
        // An empty plugin section makes the plugin start with its defaults.
        ("plugins/ros2dds", "{}".into()),
    ];
    if !args.listen.is_empty() {
        entries.push(("listen/endpoints", json(&args.listen)));
    }
    if !args.connect.is_empty() {
        entries.push(("connect/endpoints", json(&args.connect)));
    }
    if let Some(ns) = &args.namespace {
        entries.push(("plugins/ros2dds/namespace", json(ns)));
    }
    if let Some(d) = args.domain {
        entries.push(("plugins/ros2dds/domain", d.to_string()));
    }
    let mut config = Config::default();
    for (key, value) in entries {
        config
            .insert_json5(key, &value)
            .map_err(|e| format!("config {key} = {value}: {e}"))?;
    }
    Ok(config)
}

trait ToJson {
    fn to_json(&self) -> String;
}
impl ToJson for String {
    fn to_json(&self) -> String {
        let mut out = String::from("\"");
        for c in self.chars() {
            match c {
                '"' => out.push_str("\\\""),
                '\\' => out.push_str("\\\\"),
                c if (c as u32) < 0x20 => out.push_str(&format!("\\u{:04x}", c as u32)),
                c => out.push(c),
            }
        }
        out.push('"');
        out
    }
}
impl ToJson for Vec<String> {
    fn to_json(&self) -> String {
        let items: Vec<String> = self.iter().map(|s| s.to_json()).collect();
        format!("[{}]", items.join(","))
    }
}

#[tokio::main]
async fn main() -> ExitCode {
    zenoh::init_log_from_env_or("z=info");
    let args = match parse(std::env::args().skip(1)) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("zenoh-bridge-ros2dds: {e}");
            return ExitCode::from(2);
        }
    };
    let config = match config(&args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("zenoh-bridge-ros2dds: {e}");
            return ExitCode::from(2);
        }
    };
    let mut plugins = PluginsManager::static_plugins_only();
    plugins.declare_static_plugin::<zenoh_plugin_ros2dds::ROS2Plugin, &str>("ros2dds", true);
    let mut runtime = match RuntimeBuilder::new(config)
        .plugins_manager(plugins)
        .build()
        .await
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("zenoh-bridge-ros2dds: cannot build the Zenoh runtime: {e}");
            return ExitCode::from(1);
        }
    };
    if let Err(e) = runtime.start().await {
        eprintln!("zenoh-bridge-ros2dds: cannot start the Zenoh runtime: {e}");
        return ExitCode::from(1);
    }
    eprintln!("zenoh-bridge-ros2dds: started");
    // The bridge runs until it is killed; the interop test kills it.
    std::future::pending::<()>().await;
    ExitCode::SUCCESS
}
