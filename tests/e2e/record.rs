//! Recordings, replay and the live Foxglove view, end to end: real `mergebed` processes over
//! Zenoh on loopback, the files read back with the `mcap` crate, a WebSocket client of our own.

use crate::support::{free_port, mergebed_bin, report, scenario_path, temp_dir, text, wait};
use futures_util::{SinkExt, StreamExt};
use mergebed_protocol::wire::{decode, Message as Wire, Sync};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;
use tokio_tungstenite::tungstenite::{client::IntoClientRequest, http::HeaderValue, Message};

const VIEWS: [&str; 5] = ["truth", "measured", "command", "event", "qp"];

fn start_run(out: &Path, extra: &[&str]) -> Child {
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let mut args = vec!["--listen", &listen];
    args.extend(extra);
    crate::support::start_run(&scenario_path("lab-5-robots.toml"), out, &args)
}

fn replay(file: &Path, extra: &[&str]) -> Output {
    Command::new(mergebed_bin())
        .arg("replay")
        .arg(file)
        .args(extra)
        .output()
        .expect("run mergebed replay")
}

/// A recorded lockstep run of the lab scenario (one per test binary run).
fn lockstep_recording() -> PathBuf {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = temp_dir("record-lockstep");
        assert!(wait(start_run(&dir, &[]), Duration::from_secs(120)).success());
        dir.shared()
    })
    .clone()
}

/// A recorded realtime run of the lab scenario at 3x (one per test binary run).
fn realtime_recording() -> PathBuf {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = temp_dir("record-realtime");
        let run = start_run(&dir, &["--clock", "realtime", "--speed", "3"]);
        assert!(wait(run, Duration::from_secs(180)).success());
        dir.shared()
    })
    .clone()
}

#[test]
fn a_recorded_lockstep_run_holds_every_channel_and_the_reports_counts() {
    let dir = lockstep_recording();
    assert!(
        !dir.join("recordings").exists(),
        "the per-process recordings are merged and removed"
    );
    let bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    let mut per_topic: HashMap<String, u64> = HashMap::new();
    let mut sent: BTreeMap<String, u64> = BTreeMap::new();
    let mut feeds = BTreeSet::new();
    let mut truth_with_margin = 0;
    let mut fields: HashMap<String, BTreeSet<String>> = HashMap::new();
    // Lockstep: the measurements travel inside the plants' Instants (per vehicle).
    let mut in_instants: HashMap<u32, u64> = HashMap::new();
    let mut n = 0u64;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        n += 1;
        *per_topic.entry(m.channel.topic.clone()).or_default() += 1;
        let meta = &m.channel.metadata;
        match meta.get("mergebed.kind").map(String::as_str) {
            Some("wire") => {
                let channel = meta["channel"].clone();
                let kind = u32::from_le_bytes(m.data[2..6].try_into().unwrap());
                let expected = [
                    "measurement",
                    "command",
                    "state",
                    "neighbour",
                    "index",
                    "sync",
                ];
                assert_eq!(expected[kind as usize], channel, "{}", m.channel.topic);
                assert!(m.channel.topic.contains(&format!("/{channel}/")));
                assert_eq!(m.channel.message_encoding, "mergebed-wire-v1");
                if let Ok(Wire::Sync(Sync::Instant { measured, .. })) = decode(&m.data) {
                    for x in measured {
                        *in_instants.entry(x.vehicle).or_default() += 1;
                    }
                }
                *sent.entry(channel).or_default() += 1;
            }
            Some("feed") => {
                feeds.insert(meta["member"].clone());
            }
            Some("view") if m.channel.topic != "/scene" => {
                assert_eq!(m.channel.message_encoding, "json");
                let v: Value = serde_json::from_slice(&m.data).unwrap();
                assert!(v["t"].is_number(), "{}: {v}", m.channel.topic);
                if m.channel.topic.ends_with("/truth") {
                    assert!(v["x"].is_number() && v["v"].is_number() && v["u"].is_number());
                    truth_with_margin += (v.get("b1").is_some() || v.get("b2").is_some()) as u32;
                }
                fields
                    .entry(m.channel.topic.clone())
                    .or_default()
                    .extend(v.as_object().unwrap().keys().cloned());
            }
            Some("view") => {}
            other => panic!("channel {} of kind {other:?}", m.channel.topic),
        }
    }
    assert_eq!(summary.stats.unwrap().message_count, n);
    let r = report(&dir);
    for (channel, count) in r["messages"].as_object().unwrap() {
        assert_eq!(
            sent.get(channel).copied().unwrap_or(0),
            count["sent"].as_u64().unwrap(),
            "{channel}"
        );
    }
    // Every wire channel but the measurements, which travel inside the barrier in lockstep.
    assert_eq!(sent.len(), 5, "every wire channel is recorded: {sent:?}");
    assert!(!sent.contains_key("measurement"), "{sent:?}");
    let vehicles = r["vehicles"].as_u64().unwrap();
    let mut expected_feeds: BTreeSet<String> =
        (1..=vehicles).map(|v| format!("vehicle/{v}")).collect();
    expected_feeds.insert("coordinator/0".into());
    expected_feeds.insert("plant/0".into());
    assert_eq!(feeds, expected_feeds);
    let run_id = summary
        .channels
        .values()
        .find(|c| c.topic.contains("/state/"))
        .map(|c| c.topic.split('/').nth(1).unwrap().to_string())
        .unwrap();
    for v in 1..=vehicles {
        for view in VIEWS {
            let topic = format!("/vehicle/{v}/{view}");
            assert!(per_topic.get(&topic).copied().unwrap_or(0) > 0, "{topic}");
        }
        // Each measurement taken has its decoded view, each state report its event.
        let measurements = in_instants[&(v as u32)];
        assert!(measurements > 0);
        assert_eq!(per_topic[&format!("/vehicle/{v}/measured")], measurements);
        let reports = per_topic[&format!("mergebed/{run_id}/state/{v}")];
        assert_eq!(per_topic[&format!("/vehicle/{v}/event")], reports);
        // One truth sample per body and sensing instant, as in samples.csv.
        let rows = std::fs::read_to_string(dir.join("samples.csv")).unwrap();
        let in_csv = rows
            .lines()
            .skip(1)
            .filter(|l| l.split(',').nth(2) == Some(&v.to_string()))
            .count() as u64;
        assert_eq!(per_topic[&format!("/vehicle/{v}/truth")], in_csv);
    }
    assert!(per_topic["/scene"] > 0);
    assert!(truth_with_margin > 0, "the truth views carry b1/b2");
    let scene = summary
        .channels
        .values()
        .find(|c| c.topic == "/scene")
        .unwrap();
    assert_eq!(scene.schema.as_ref().unwrap().name, "foxglove.SceneUpdate");
    // Every path the shipped Foxglove layout plots is a field the recording has.
    let layout: Value = serde_json::from_str(
        &std::fs::read_to_string(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../foxglove/mergebed-layout.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let mut paths = 0;
    for (panel, config) in layout["configById"].as_object().unwrap() {
        if let Some(topics) = config.get("topics").and_then(Value::as_object) {
            for t in topics.keys() {
                assert!(per_topic.contains_key(t), "{panel}: {t}");
            }
        }
        for p in config
            .get("paths")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            let (topic, field) = p["value"].as_str().unwrap().split_once('.').unwrap();
            let channel = summary.channels.values().find(|c| c.topic == topic);
            let declared: Value = channel
                .and_then(|c| c.schema.as_ref())
                .map(|s| serde_json::from_slice(&s.data).unwrap())
                .unwrap_or(Value::Null);
            assert!(
                declared["properties"].get(field).is_some(),
                "{panel}: {topic}.{field} is not a field of a recorded channel"
            );
            paths += 1;
        }
    }
    assert!(paths >= 40, "{paths}");
    // And every field the views carry is declared in their schema.
    for (topic, seen) in &fields {
        let c = summary
            .channels
            .values()
            .find(|c| &c.topic == topic)
            .unwrap();
        let declared: Value = serde_json::from_slice(&c.schema.as_ref().unwrap().data).unwrap();
        for f in seen {
            assert!(
                declared["properties"].get(f).is_some(),
                "{topic}.{f} undeclared"
            );
        }
    }
}

#[test]
fn a_realtime_lab_run_replays_without_a_difference() {
    let dir = realtime_recording();
    let refused = crate::support::refused(&report(&dir));
    assert!(
        refused.is_empty(),
        "a member's messages were refused: {refused:?}"
    );
    let file = dir.join("run.mcap");
    let out = replay(&file, &[]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", text(&out.stderr));
    assert!(stdout.contains("no difference in 7 member(s)"), "{stdout}");
    for member in ["coordinator", "plant 0", "vehicle 1", "vehicle 5"] {
        assert!(
            stdout.contains(&format!("{member}: ")),
            "{member}: {stdout}"
        );
    }
    // The vehicles took several inputs per batch at least once: the batch ends are in the feed.
    let one = replay(&file, &["--vehicle", "3"]);
    let stdout = text(&one.stdout);
    assert!(one.status.success(), "{stdout}");
    assert!(
        stdout.contains("vehicle 3: ") && !stdout.contains("vehicle 1: "),
        "{stdout}"
    );
    assert!(stdout.contains("no difference in 1 member(s)"), "{stdout}");
    let missing = replay(&file, &["--vehicle", "42"]);
    assert_eq!(missing.status.code(), Some(2));
    assert!(
        text(&missing.stderr).contains("no feed for vehicle 42"),
        "{}",
        text(&missing.stderr)
    );
}

/// Realtime decisions do not depend on how the driver batched a vehicle's inputs: the recorded
/// inputs of a realtime run, re-cut (every input alone, each batch reversed, two batches as one)
/// and fed to fresh vehicles, give nearly the same number of decisions (measured: 150 in the
/// run; 151 each input alone, 158 reversed, 135 two batches as one). Not exactly the same:
/// a vehicle that decides after each input may decide on a measurement and then again on the
/// neighbour update that came with it, where the run decided once on both.
#[test]
fn realtime_decisions_hardly_depend_on_how_inputs_were_batched() {
    use mergebed_record::replay::{rebatch, Rebatch};
    let file = realtime_recording().join("run.mcap");
    for how in [Rebatch::EachInput, Rebatch::Reversed, Rebatch::Pairs] {
        let d = rebatch(&file, how).unwrap();
        assert_eq!(d.len(), 5, "{how:?}: {d:?}");
        let recorded: usize = d.iter().map(|x| x.recorded).sum();
        let rebatched: usize = d.iter().map(|x| x.rebatched).sum();
        assert!(recorded > 20, "{how:?}: {d:?}");
        let drift = rebatched.abs_diff(recorded) as f64 / recorded as f64;
        eprintln!(
            "{how:?}: {recorded} recorded, {rebatched} re-cut ({:.1}%)",
            100.0 * drift
        );
        // Taking two batches as one also skips a decision instant (the first batch's
        // measurement is superseded by the second's before anything is decided): that one
        // changes what the vehicle sees, not only how, and decides up to a fifth less often.
        let bound = if how == Rebatch::Pairs { 0.20 } else { 0.10 };
        assert!(
            drift <= bound,
            "{how:?}: {recorded} against {rebatched}: {d:?}"
        );
        for x in &d {
            assert!(
                x.rebatched.abs_diff(x.recorded) <= 3 + x.recorded / 5,
                "{how:?}: {x:?}"
            );
        }
    }
}

/// Rewrites a recording with one of vehicle 3's commands changed (a valid file, not a corrupt
/// one): replay must point at that command.
fn with_one_command_changed(src: &Path, dst: &Path) -> u64 {
    let bytes = std::fs::read(src).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mut w = mcap::Writer::with_options(
        std::io::BufWriter::new(std::fs::File::create(dst).unwrap()),
        mcap::WriteOptions::new().compression(None).profile(""),
    )
    .unwrap();
    for index in &summary.metadata_indexes {
        w.write_metadata(&mcap::read::metadata(&bytes, index).unwrap())
            .unwrap();
    }
    let mut changed = None;
    let mut seen = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let mut m = m.unwrap();
        if m.channel.topic.ends_with("/command/3") {
            seen += 1;
            if seen == 3 {
                let mut data = m.data.to_vec();
                let u = f64::from_le_bytes(data[18..26].try_into().unwrap());
                data[18..26].copy_from_slice(&(u + 0.125).to_le_bytes());
                changed = Some(m.sequence as u64);
                m.data = data.into();
            }
        }
        w.write(&m).unwrap();
    }
    w.finish().unwrap();
    changed.expect("vehicle 3 sent at least 3 commands")
}

#[test]
fn replay_finds_a_changed_command_and_says_where() {
    let dir = lockstep_recording();
    let same = replay(&dir.join("run.mcap"), &[]);
    assert!(same.status.success(), "{}", text(&same.stdout));
    let edited_dir = temp_dir("record-edited");
    let edited = edited_dir.join("edited.mcap");
    let output = with_one_command_changed(&dir.join("run.mcap"), &edited);
    let out = replay(&edited, &[]);
    let stdout = text(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}{}", text(&out.stderr));
    assert!(
        stdout.contains("vehicle 3: ") && stdout.contains("DIFFERS"),
        "{stdout}"
    );
    assert!(
        stdout.contains(&format!("(output {output} of vehicle 3)")),
        "{stdout}"
    );
    assert!(
        stdout.contains("recorded: Command(") && stdout.contains("replayed: Command("),
        "{stdout}"
    );
    assert!(stdout.contains("1 of 7 member(s) differ"), "{stdout}");
}

#[test]
fn corrupted_truncated_and_foreign_files_are_refused_clearly() {
    let dir = lockstep_recording();
    let good = std::fs::read(dir.join("run.mcap")).unwrap();
    let scratch = temp_dir("record-corrupt");
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "flipped.mcap",
            {
                let mut b = good.clone();
                let i = b.len() / 2;
                b[i] ^= 0x5a;
                b[i + 1] ^= 0xa5;
                b
            },
            "corrupted",
        ),
        (
            "truncated.mcap",
            good[..good.len() * 2 / 3].to_vec(),
            "truncated",
        ),
        ("empty.mcap", Vec::new(), "not a complete MCAP file"),
        (
            "report.mcap",
            std::fs::read(dir.join("report.json")).unwrap(),
            "not a complete MCAP file",
        ),
    ];
    for (name, bytes, expect) in cases {
        let path = scratch.join(name);
        std::fs::write(&path, bytes).unwrap();
        let out = replay(&path, &[]);
        let stderr = text(&out.stderr);
        assert_eq!(
            out.status.code(),
            Some(2),
            "{name}: {stderr}{}",
            text(&out.stdout)
        );
        assert!(stderr.contains(expect), "{name}: {stderr}");
        assert!(
            stderr.contains(name),
            "{name}: the error names the file: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
    }
    let out = replay(&scratch.join("absent.mcap"), &[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out.stderr).contains("cannot read"),
        "{}",
        text(&out.stderr)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_foxglove_client_sees_every_vehicle_channel_live() {
    let dir = temp_dir("record-foxglove");
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let run = start_run(
        &dir,
        &[
            "--clock",
            "realtime",
            "--speed",
            "1.5",
            "--foxglove",
            &addr,
            "--no-record",
        ],
    );
    let deadline = tokio::time::Instant::now() + Duration::from_secs(90);
    let mut ws = crate::support::foxglove_client(&addr, deadline).await;
    // A client of the older subprotocol name (Lichtblick, Foxglove Studio before the SDK) is
    // served too, under its own name, with the same protocol: the server's info, then the
    // channels.
    let mut legacy = format!("ws://{addr}").into_client_request().unwrap();
    legacy.headers_mut().insert(
        "sec-websocket-protocol",
        HeaderValue::from_static("foxglove.websocket.v1"),
    );
    let (mut old, answer) = tokio_tungstenite::connect_async(legacy)
        .await
        .expect("a foxglove.websocket.v1 client is accepted");
    assert_eq!(
        answer.headers().get("sec-websocket-protocol").unwrap(),
        "foxglove.websocket.v1"
    );
    let mut ops = Vec::new();
    while !ops.iter().any(|o| o == "advertise") {
        match tokio::time::timeout_at(deadline, old.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                ops.push(v["op"].as_str().unwrap_or_default().to_string());
            }
            Ok(Some(Ok(_))) => {}
            other => panic!("the legacy client's stream ended: {other:?} after {ops:?}"),
        }
    }
    assert_eq!(
        ops.first().map(String::as_str),
        Some("serverInfo"),
        "{ops:?}"
    );
    drop(old);
    let mut topics: HashMap<u64, String> = HashMap::new();
    let mut subscriptions: HashMap<u32, String> = HashMap::new();
    let mut got: HashMap<String, u64> = HashMap::new();
    let wanted: BTreeSet<String> = (1..=5)
        .flat_map(|v| VIEWS.iter().map(move |view| format!("/vehicle/{v}/{view}")))
        .chain(["/scene".to_string()])
        .collect();
    while !wanted.iter().all(|t| got.contains_key(t)) {
        let frame = match tokio::time::timeout_at(deadline, ws.next()).await {
            Ok(Some(Ok(f))) => f,
            other => {
                let missing: Vec<&String> =
                    wanted.iter().filter(|t| !got.contains_key(*t)).collect();
                panic!("stream ended ({other:?}); never got {missing:?}");
            }
        };
        match frame {
            Message::Text(t) => {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] == "advertise" {
                    let mut subscribe = Vec::new();
                    for c in v["channels"].as_array().unwrap() {
                        let id = c["id"].as_u64().unwrap();
                        let topic = c["topic"].as_str().unwrap().to_string();
                        if topic.starts_with("/vehicle/") {
                            assert_eq!(c["encoding"], "json", "{topic}");
                            assert_eq!(c["schemaEncoding"], "jsonschema", "{topic}");
                        }
                        let sub = subscriptions.len() as u32 + 1;
                        subscriptions.insert(sub, topic.clone());
                        topics.insert(id, topic);
                        subscribe.push(serde_json::json!({"id": sub, "channelId": id}));
                    }
                    let op = serde_json::json!({"op": "subscribe", "subscriptions": subscribe});
                    ws.send(Message::Text(op.to_string().into())).await.unwrap();
                }
            }
            Message::Binary(b) => {
                assert_eq!(b[0], 1, "message data opcode");
                let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                let topic = subscriptions[&sub].clone();
                if topic.starts_with("/vehicle/") {
                    let v: Value = serde_json::from_slice(&b[13..]).unwrap();
                    assert!(v["t"].is_number(), "{topic}: {v}");
                }
                *got.entry(topic).or_default() += 1;
            }
            _ => {}
        }
    }
    for t in &wanted {
        assert!(topics.values().any(|x| x == t), "{t} advertised");
    }
    drop(ws);
    let status = tokio::task::spawn_blocking(move || wait(run, Duration::from_secs(120)))
        .await
        .unwrap();
    assert!(status.success());
    // The live view changes no figure of the run.
    let r = report(&dir);
    assert_eq!(r["completed"], 5);
    assert_eq!(r["messages"]["command"]["rejected"], 0);
}

#[test]
fn a_live_view_and_a_recording_change_no_figure_of_a_run() {
    let recorded = report(&lockstep_recording());
    let dir = temp_dir("record-live-lockstep");
    let run = start_run(&dir, &["--foxglove", "127.0.0.1:0", "--no-record"]);
    assert!(wait(run, Duration::from_secs(120)).success());
    assert!(!dir.join("run.mcap").exists());
    let strip = |mut v: Value| {
        v.as_object_mut().unwrap().remove("timing");
        v
    };
    assert_eq!(strip(report(&dir)), strip(recorded));
}

/// A small JSON Schema (2020-12) checker for the keywords our schemas use: `$ref` to `$defs`,
/// `oneOf`, `const`, `type`, `enum`, `minimum`, `properties`, `required`,
/// `additionalProperties`, `prefixItems`, `items`, `minItems`, `maxItems`.
fn check(schema: &Value, root: &Value, v: &Value, at: &str, errors: &mut Vec<String>) {
    if let Some(r) = schema.get("$ref").and_then(Value::as_str) {
        let name = r.strip_prefix("#/$defs/").expect("local refs only");
        return check(&root["$defs"][name], root, v, at, errors);
    }
    if let Some(options) = schema.get("oneOf").and_then(Value::as_array) {
        let ok = options
            .iter()
            .filter(|o| {
                let mut e = Vec::new();
                check(o, root, v, at, &mut e);
                e.is_empty()
            })
            .count();
        if ok != 1 {
            errors.push(format!("{at}: matches {ok} of the oneOf options: {v}"));
        }
        return;
    }
    if let Some(c) = schema.get("const") {
        if c != v {
            errors.push(format!("{at}: {v} is not {c}"));
        }
    }
    if let Some(t) = schema.get("type") {
        let types: Vec<&str> = match t {
            Value::String(s) => vec![s.as_str()],
            Value::Array(a) => a.iter().filter_map(Value::as_str).collect(),
            _ => panic!("bad type in schema at {at}"),
        };
        let is = |name: &str| match name {
            "object" => v.is_object(),
            "array" => v.is_array(),
            "string" => v.is_string(),
            "number" => v.is_number(),
            "integer" => v.is_u64() || v.is_i64(),
            "boolean" => v.is_boolean(),
            "null" => v.is_null(),
            other => panic!("unknown type {other}"),
        };
        if !types.iter().any(|t| is(t)) {
            errors.push(format!("{at}: {v} is not of type {types:?}"));
            return;
        }
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array) {
        if !e.contains(v) {
            errors.push(format!("{at}: {v} is not one of {e:?}"));
        }
    }
    if let (Some(min), Some(x)) = (schema.get("minimum").and_then(Value::as_f64), v.as_f64()) {
        if x < min {
            errors.push(format!("{at}: {x} < {min}"));
        }
    }
    if let Some(map) = v.as_object() {
        let props = schema.get("properties").and_then(Value::as_object);
        for r in schema
            .get("required")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            if !map.contains_key(r.as_str().unwrap()) {
                errors.push(format!("{at}: missing {r}"));
            }
        }
        for (k, x) in map {
            let here = format!("{at}.{k}");
            match (
                props.and_then(|p| p.get(k)),
                schema.get("additionalProperties"),
            ) {
                (Some(s), _) => check(s, root, x, &here, errors),
                (None, Some(Value::Bool(false))) => {
                    errors.push(format!("{here}: not in the schema"))
                }
                (None, Some(s)) if s.is_object() => check(s, root, x, &here, errors),
                _ => {}
            }
        }
    }
    if let Some(items) = v.as_array() {
        let prefix = schema.get("prefixItems").and_then(Value::as_array);
        let n = prefix.map_or(0, Vec::len);
        for (i, x) in items.iter().enumerate() {
            let here = format!("{at}[{i}]");
            match (prefix.and_then(|p| p.get(i)), schema.get("items")) {
                (Some(s), _) => check(s, root, x, &here, errors),
                (None, Some(Value::Bool(false))) => {
                    errors.push(format!("{here}: more than {n} items"))
                }
                (None, Some(s)) => check(s, root, x, &here, errors),
                (None, None) => {}
            }
        }
        let len = items.len() as u64;
        if schema
            .get("minItems")
            .and_then(Value::as_u64)
            .is_some_and(|m| len < m)
        {
            errors.push(format!("{at}: fewer than minItems"));
        }
        if schema
            .get("maxItems")
            .and_then(Value::as_u64)
            .is_some_and(|m| len > m)
        {
            errors.push(format!("{at}: more than maxItems"));
        }
    }
}

pub(crate) fn schema(name: &str) -> Value {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../docs/schemas")
        .join(name);
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

pub(crate) fn violations(schema: &Value, v: &Value) -> Vec<String> {
    let mut errors = Vec::new();
    check(schema, schema, v, "$", &mut errors);
    errors
}

#[test]
fn reports_and_figures_follow_their_json_schemas() {
    let report_schema = schema("report.schema.json");
    let figures_schema = schema("figures.schema.json");
    for dir in [lockstep_recording(), realtime_recording()] {
        let r = report(&dir);
        assert_eq!(
            violations(&report_schema, &r),
            Vec::<String>::new(),
            "{}",
            dir.display()
        );
        let mut kinds = BTreeSet::new();
        for entry in std::fs::read_dir(dir.join("figures")).unwrap() {
            let path = entry.unwrap().path();
            let f: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            kinds.insert(
                f["role"]
                    .as_object()
                    .unwrap()
                    .keys()
                    .next()
                    .unwrap()
                    .clone(),
            );
            assert_eq!(
                violations(&figures_schema, &f),
                Vec::<String>::new(),
                "{}",
                path.display()
            );
        }
        assert_eq!(kinds.len(), 3, "{kinds:?}");
    }
    // The checker is strict both ways: an unknown field and a missing one are both caught.
    let mut r = report(&lockstep_recording());
    r["per_vehicle"][0]["surprise"] = Value::from(1);
    r.as_object_mut().unwrap().remove("sim_time");
    r["mode"] = Value::from("sometimes");
    let found = violations(&report_schema, &r);
    assert_eq!(found.len(), 3, "{found:?}");
    let out = temp_dir("record-schema-sim");
    let sim = Command::new(mergebed_bin())
        .arg("sim")
        .arg(scenario_path("lab-2-robots.toml"))
        .args(["--no-record", "--mode", "time", "--out"])
        .arg(&out)
        .args([
            "--set",
            "network.loss=0.1",
            "--set",
            "network.channels.command.delay_s=0.05",
            "--set",
            "network.partitions=[{vehicles=[2],from_s=1,to_s=3}]",
        ])
        .output()
        .unwrap();
    assert!(sim.status.success());
    let r = report(&out);
    assert_eq!(r["network"]["partitions"].as_array().unwrap().len(), 1);
    assert_eq!(violations(&report_schema, &r), Vec::<String>::new());
}

/// The role processes started by hand (two plants, one owning vehicle 3 alone, as a robot bridge
/// would), each with its own `--record`: every file replays on its own.
#[test]
fn every_role_process_records_itself_and_each_file_replays() {
    let dir = temp_dir("record-roles");
    let port = free_port();
    let scenario = scenario_path("lab-5-robots.toml");
    let common = |role: &str, extra: &[&str], file: &str| {
        let mut c = Command::new(mergebed_bin());
        c.arg(role)
            .args(["--run-id", &format!("roles-{}", std::process::id())])
            .arg("--scenario")
            .arg(&scenario)
            .args(["--plants", "2", "--record"])
            .arg(dir.join(file))
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        c.spawn().unwrap()
    };
    let listen = format!("tcp/127.0.0.1:{port}");
    let mut children = vec![common(
        "coordinator",
        &["--listen", &listen],
        "coordinator.mcap",
    )];
    let connect = ["--connect", listen.as_str()];
    let with = |more: &[&'static str]| -> Vec<&str> {
        connect
            .iter()
            .copied()
            .chain(more.iter().copied())
            .collect()
    };
    children.push(common(
        "plant",
        &with(&["--id", "0", "--vehicles", "1,2,4,5"]),
        "plant-0.mcap",
    ));
    children.push(common(
        "plant",
        &with(&["--id", "1", "--vehicles", "3"]),
        "plant-1.mcap",
    ));
    for v in ["1", "2", "3", "4", "5"] {
        let file = format!("vehicle-{v}.mcap");
        children.push(common("vehicle", &with(&["--id", v]), &file));
    }
    for c in children {
        assert!(wait(c, Duration::from_secs(120)).success());
    }
    for file in [
        "coordinator",
        "plant-0",
        "plant-1",
        "vehicle-1",
        "vehicle-3",
        "vehicle-5",
    ] {
        let path = dir.join(format!("{file}.mcap"));
        let out = replay(&path, &[]);
        let stdout = text(&out.stdout);
        assert!(
            out.status.success(),
            "{file}: {stdout}{}",
            text(&out.stderr)
        );
        assert!(
            stdout.contains("no difference in 1 member(s)"),
            "{file}: {stdout}"
        );
        assert!(
            stdout.contains(&format!("{}: ", file.replace('-', " "))),
            "{file}: {stdout}"
        );
    }
    // A process's own recording has the decoded views of what it handled and sent.
    let bytes = std::fs::read(dir.join("plant-1.mcap")).unwrap();
    let topics: BTreeSet<String> = mcap::Summary::read(&bytes)
        .unwrap()
        .unwrap()
        .channels
        .values()
        .map(|c| c.topic.clone())
        .collect();
    for t in [
        "/vehicle/3/truth",
        "/vehicle/3/measured",
        "/vehicle/3/command",
        "/scene",
    ] {
        assert!(topics.contains(t), "{t}: {topics:?}");
    }
    assert!(
        !topics.contains("/vehicle/1/truth"),
        "plant 1 owns only vehicle 3"
    );
}
