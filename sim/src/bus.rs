//! The in-memory bus: every role of a run in one process, driven by a queue of real wire
//! messages. This is `mergebed sim`, the reference simulator.
//!
//! It routes the way Zenoh does: each role subscribes to the same key expressions its process
//! would (`Keys::*_inputs`), every message is published on `Keys::of` its content, encoded and
//! decoded with the one wire module, and counted per channel as Zenoh subscribers would see it:
//! one `sent` per publication, one `received` per subscriber that gets it. A role that is done
//! has left the network (its process would have exited) and receives nothing more.
//!
//! Every delivery travels on a link (sender, receiver). Delivery is FIFO over all links by
//! default. With [`SimOptions::shuffle`] the bus instead picks, at every step, a random link and
//! delivers its oldest message: order is kept per link (as Zenoh keeps it between two sessions)
//! and scrambled between links, so that, e.g., a plant's measurement may reach a vehicle after
//! the coordinator's `Go` that it caused. The lockstep protocol claims that this never changes
//! a decision; the tests check it.

use mergebed_common::role::Role;
use mergebed_common::scenario::Scenario;
use mergebed_protocol::counts::MessageCounts;
use mergebed_protocol::keys::Member;
use mergebed_protocol::keys::{Channel, Keys};
use mergebed_protocol::wire::{self, Message};
use mergebed_protocol::{Clock, Mode, Rejection};
use mergebed_record::feed::{Call, Outcome};
use mergebed_record::file::{RunHeader, Writer};
use mergebed_record::merge::assembled_views;
use mergebed_record::tap::WriterSink;
use mergebed_record::views::Views;
use mergebed_run::assemble::{self, RunInfo};
use mergebed_run::output::{CrossingProgress, RunData};
use mergebed_run::spec::{AnyRole, RunSpec};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::Path;
use std::rc::Rc;
use std::time::Instant;

#[derive(Debug, Clone)]
pub struct SimOptions {
    pub mode: Mode,
    /// Number of plants the vehicles are split over (round robin by id); 1 by default.
    pub plants: u32,
    /// Keep the per-sample rows (the truth samples behind plots, samples.csv and Fig. 5).
    pub keep_traces: bool,
    /// Keep every QP's input and solution (qp_trace.jsonl); a sweep asks for it with `--trace`.
    pub keep_qp_trace: bool,
    pub progress: bool,
    /// Scramble delivery order between senders with this seed (see the module documentation).
    pub shuffle: Option<u64>,
    /// Send `Go` to every vehicle at every instant, as earlier builds did (tests check that
    /// this changes no decision; see `Coordinator::go_to_everyone`).
    pub go_to_everyone: bool,
}

/// What the bus records when asked to (see [`run_recorded`]).
struct Recorder {
    writer: Writer,
    views: Views,
    members: Vec<Member>,
    error: Option<String>,
}

impl Recorder {
    fn call(
        &mut self,
        node: usize,
        call: &Call,
        input: Option<&Message>,
        result: Result<&[Message], &Rejection>,
    ) {
        if self.error.is_some() {
            return;
        }
        let (outcome, outputs) = Outcome::of(result);
        let member = self.members[node];
        if let Err(e) = self
            .writer
            .call(member, call.clone(), None, input, outcome, outputs)
        {
            self.error = Some(e);
            return;
        }
        let mut sink = WriterSink {
            writer: &mut self.writer,
            error: &mut self.error,
        };
        for m in outputs {
            self.views.wire(m, &mut sink);
        }
    }
}

impl SimOptions {
    pub fn new(mode: Mode) -> SimOptions {
        SimOptions {
            mode,
            plants: 1,
            keep_traces: true,
            keep_qp_trace: true,
            progress: false,
            shuffle: None,
            go_to_everyone: false,
        }
    }
}

/// Who receives what: the key expressions each node subscribed to. The roles use two forms,
/// exact keys and `prefix/**`, and that is all this matcher understands. A run publishes on a
/// few hundred keys about a hundred thousand times, so each key's subscribers are worked out once.
#[derive(Default)]
struct Subscriptions {
    exact: HashMap<String, Vec<usize>>,
    prefixes: Vec<(String, usize)>,
    known: HashMap<String, Rc<[usize]>>,
}

impl Subscriptions {
    fn add(&mut self, node: usize, keys: Vec<String>) {
        self.known.clear();
        for key in keys {
            match key.strip_suffix("/**") {
                Some(prefix) => self.prefixes.push((format!("{prefix}/"), node)),
                None => self.exact.entry(key).or_default().push(node),
            }
        }
    }

    /// The subscribers of `key`, in node order, each once.
    fn of(&mut self, key: String) -> Rc<[usize]> {
        if let Some(nodes) = self.known.get(&key) {
            return nodes.clone();
        }
        let mut out: Vec<usize> = self.exact.get(&key).cloned().unwrap_or_default();
        out.extend(
            self.prefixes
                .iter()
                .filter(|(p, _)| key.starts_with(p.as_str()))
                .map(|(_, n)| *n),
        );
        out.sort_unstable();
        out.dedup();
        let nodes: Rc<[usize]> = out.into();
        self.known.insert(key, nodes.clone());
        nodes
    }
}

/// One message on its way: its channel and its bytes, shared by every subscriber (the last one
/// to take them takes them without a copy).
type Delivery = (Channel, Rc<Vec<u8>>);

/// Deliveries waiting.
enum Queue {
    /// In the order they were published, over all links (the default).
    Fifo(VecDeque<(usize, Delivery)>),
    /// One FIFO per link (sender, receiver), as on Zenoh, and a seeded random link at every step
    /// ([`SimOptions::shuffle`]).
    Shuffled {
        links: BTreeMap<(usize, usize), VecDeque<Delivery>>,
        rng: Box<ChaCha8Rng>,
    },
}

impl Queue {
    fn new(shuffle: Option<u64>) -> Queue {
        match shuffle {
            None => Queue::Fifo(VecDeque::new()),
            Some(seed) => Queue::Shuffled {
                links: BTreeMap::new(),
                rng: Box::new(ChaCha8Rng::seed_from_u64(seed)),
            },
        }
    }

    fn push(&mut self, link: (usize, usize), delivery: Delivery) {
        match self {
            Queue::Fifo(order) => order.push_back((link.1, delivery)),
            Queue::Shuffled { links, .. } => links.entry(link).or_default().push_back(delivery),
        }
    }

    /// The next delivery: (receiver, delivery).
    fn pop(&mut self) -> Option<(usize, Delivery)> {
        match self {
            Queue::Fifo(order) => order.pop_front(),
            Queue::Shuffled { links, rng } => {
                // In link order, so that the seed alone decides.
                let waiting: Vec<(usize, usize)> = links
                    .iter()
                    .filter(|(_, q)| !q.is_empty())
                    .map(|(l, _)| *l)
                    .collect();
                if waiting.is_empty() {
                    return None;
                }
                let link = waiting[rng.random_range(0..waiting.len())];
                let delivery = links.get_mut(&link)?.pop_front()?;
                Some((link.1, delivery))
            }
        }
    }
}

/// Publishes what `sender` said: encodes it with the wire module, counts it, and queues its
/// bytes once per subscriber (each decodes them, as on Zenoh).
struct Network {
    keys: Keys,
    subscriptions: Subscriptions,
    queue: Queue,
    counts: MessageCounts,
}

impl Network {
    fn publish(&mut self, sender: usize, messages: Vec<Message>) {
        for message in messages {
            let bytes = Rc::new(wire::encode(&message));
            let channel = Channel::of(&message);
            self.counts.get_mut(channel).count_sent(bytes.len());
            for &receiver in self.subscriptions.of(self.keys.of(&message)).iter() {
                self.queue
                    .push((sender, receiver), (channel, bytes.clone()));
            }
        }
    }
}

/// Runs one scenario in one mode to the end.
pub fn run(scenario: &Scenario, opts: &SimOptions) -> RunData {
    // Without a recording, only a plant count the scenario refuses fails, and every command
    // checks that first (`Scenario::check_plants`).
    drive(scenario, opts, None).unwrap_or_else(|e| panic!("mergebed sim: {e}"))
}

/// [`run`], recording every role's feed and messages (and the decoded views) into `path`.
pub fn run_recorded(
    scenario: &Scenario,
    opts: &SimOptions,
    path: &Path,
) -> Result<RunData, String> {
    drive(scenario, opts, Some(path))
}

fn drive(scenario: &Scenario, opts: &SimOptions, record: Option<&Path>) -> Result<RunData, String> {
    let wall = Instant::now();
    let spec = RunSpec::builder(scenario.clone(), opts.mode, Clock::Sim)
        .plants(opts.plants.max(1))
        .keep_qp_trace(opts.keep_qp_trace)
        .go_to_everyone(opts.go_to_everyone)
        .build()
        .map_err(|e| format!("scenario {}: {e}", scenario.name))?;
    let keys = Keys::new("sim");
    let (plants, clock) = (spec.plants(), spec.clock());
    let model = spec.model().clone();

    let mut nodes: Vec<AnyRole> = Vec::new();
    let mut members: Vec<(Member, Option<Vec<mergebed_protocol::VehicleId>>)> = Vec::new();
    let mut subscriptions = Subscriptions::default();
    for member in spec.members() {
        let cast = spec.cast(member, None).map_err(|e| e.to_string())?;
        subscriptions.add(nodes.len(), cast.inputs(&keys));
        members.push((member, cast.vehicles));
        nodes.push(cast.role);
    }
    let mut recorder = match record {
        Some(path) => {
            let header = RunHeader::of("sim", &spec, 1.0);
            let mut writer = Writer::create(path, &header, model.timebase.dt)?;
            for (m, vehicles) in &members {
                writer.member(*m, vehicles.as_deref())?;
            }
            Some(Recorder {
                writer,
                views: Views::new(&model),
                members: members.iter().map(|m| m.0).collect(),
                error: None,
            })
        }
        None => None,
    };

    let mut net = Network {
        keys,
        subscriptions,
        queue: Queue::new(opts.shuffle),
        counts: MessageCounts::default(),
    };
    let mut progress = CrossingProgress::new(opts.progress, spec.schedule().len());
    for (n, role) in nodes.iter_mut().enumerate() {
        let first = Call::Start.apply(role, None).result;
        if let Some(r) = recorder.as_mut() {
            r.call(n, &Call::Start, None, first.as_deref());
        }
        net.publish(n, first.unwrap_or_default());
    }
    while let Some((receiver, (channel, bytes))) = net.queue.pop() {
        let role = &mut nodes[receiver];
        if role.is_done() {
            // Its process has exited: nobody is subscribed any more.
            continue;
        }
        net.counts.get_mut(channel).received += 1;
        let call = Call::Input {
            channel,
            payload: Rc::try_unwrap(bytes).unwrap_or_else(|shared| shared.to_vec()),
        };
        let applied = call.apply(role, None);
        if let Some(m) = &applied.input {
            progress.observe(m);
        }
        if let Some(r) = recorder.as_mut() {
            r.call(
                receiver,
                &call,
                applied.input.as_ref(),
                applied.result.as_ref().map(Vec::as_slice),
            );
        }
        match applied.result {
            Ok(out) => net.publish(receiver, out),
            Err(why) => net.counts.get_mut(channel).count_rejected(&why),
        }
    }
    progress.finish();
    // The lockstep protocol always ends with `End`; an empty queue before it is a protocol bug
    // (a barrier waiting for a message nobody will send), never a result to report.
    let coordinator = plants as usize;
    assert!(
        nodes[coordinator].is_done(),
        "the in-memory bus ran dry before the run ended (lockstep protocol stalled)"
    );
    if let Some(r) = recorder.as_mut() {
        for (n, role) in nodes.iter_mut().enumerate() {
            let done = role.is_done();
            r.call(n, &Call::Stop { done }, None, Ok(&[]));
        }
    }

    let roles = nodes.iter_mut().map(Role::figures).collect();
    let info = RunInfo {
        scenario: scenario.clone(),
        mode: opts.mode,
        clock,
        schedule: spec.schedule().to_vec(),
        wall_s: wall.elapsed().as_secs_f64(),
        interrupted: false,
        keep_traces: opts.keep_traces,
    };
    let data = assemble::from_roles(&info, roles, net.counts, Vec::new());
    if let Some(mut r) = recorder {
        if let Some(e) = r.error {
            return Err(e);
        }
        assembled_views(&mut r.writer, &mut r.views, &model, &data)?;
        r.writer.finish()?;
    }
    Ok(data)
}
