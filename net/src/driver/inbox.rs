//! Figures published over Zenoh: a process publishes its figures at its end on
//! `mergebed/<run>/figures/<role>/<n>` and asks on `delivered/<role>/<n>` whether they arrived
//! ([`super::delivery::deliver_figures`]). An inbox takes them, checks them, and answers: `mergebed
//! collect` takes every process's, the launcher those of plants it did not start.

use mergebed_protocol::keys::{Keys, Member};
use mergebed_run::figures::ProcessFigures;
use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};
use tokio::sync::mpsc;
use zenoh::Session;

/// One publication on the figures keys.
pub enum Arrival {
    /// A member's figures, checked: its key is its own and its stamp (if any) is this run's.
    Figures(Box<ProcessFigures>, Vec<u8>),
    /// Not taken, and why.
    Ignored(String),
}

/// Takes the figures of run `run_id`'s members (of `only` those, if given), and answers their
/// delivery queries: `received` once a checked publication of that member came. With `only`,
/// it answers for those members alone (the others' queries find nobody, as without it).
pub struct FiguresInbox {
    rx: mpsc::UnboundedReceiver<Arrival>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    _queryables: Vec<zenoh::query::Queryable<()>>,
}

impl FiguresInbox {
    pub async fn open(
        session: &Session,
        run_id: &str,
        only: Option<Vec<Member>>,
    ) -> Result<FiguresInbox, String> {
        let keys = Keys::new(run_id);
        let (tx, rx) = mpsc::unbounded_channel();
        // The figures keys taken so far: what a delivery query is answered from. The check
        // runs in the callback (a parse, no waiting), so that the query a process sends right
        // after its publication, which zenoh hands over after it on the same thread, finds it.
        let taken: Arc<Mutex<BTreeSet<String>>> = Arc::default();
        let seen = taken.clone();
        let (run, k) = (run_id.to_string(), keys.clone());
        let wanted = only.clone();
        let subscriber = session
            .declare_subscriber(keys.figures_all())
            .callback(move |sample| {
                let key = sample.key_expr().as_str().to_string();
                let bytes = sample.payload().to_bytes().into_owned();
                let arrival = match serde_json::from_slice::<ProcessFigures>(&bytes) {
                    Err(e) => Arrival::Ignored(format!("{key}: not a figures publication ({e})")),
                    Ok(f) if key != k.figures(f.member) => {
                        Arrival::Ignored(format!("{key}: it holds the figures of {}", f.member))
                    }
                    Ok(f) if f.run.as_ref().is_some_and(|s| s.run_id != run) => {
                        Arrival::Ignored(format!(
                            "{key}: figures of run {}",
                            f.run.as_ref().expect("some").run_id
                        ))
                    }
                    Ok(f) if wanted.as_ref().is_some_and(|w| !w.contains(&f.member)) => return,
                    Ok(f) => {
                        seen.lock().expect("inbox lock").insert(key);
                        Arrival::Figures(Box::new(f), bytes)
                    }
                };
                let _ = tx.send(arrival);
            })
            .await
            .map_err(|e| format!("cannot subscribe to {}: {e}", keys.figures_all()))?;
        let asked_keys = match &only {
            None => vec![keys.delivered_all()],
            Some(members) => members.iter().map(|m| keys.delivered(*m)).collect(),
        };
        let mut queryables = Vec::new();
        for asked in asked_keys {
            let (answer_keys, taken) = (keys.clone(), taken.clone());
            let q = session
                .declare_queryable(asked.clone())
                .callback(move |query| {
                    use zenoh::Wait;
                    let figures = answer_keys.figures_of_delivered(query.key_expr().as_str());
                    let have =
                        figures.is_some_and(|k| taken.lock().expect("inbox lock").contains(&k));
                    let answer = if have {
                        super::delivery::DELIVERED
                    } else {
                        super::delivery::NOT_DELIVERED
                    };
                    let _ = query.reply(query.key_expr().clone(), answer).wait();
                })
                .await
                .map_err(|e| format!("cannot declare {asked}: {e}"))?;
            queryables.push(q);
        }
        Ok(FiguresInbox {
            rx,
            _subscriber: subscriber,
            _queryables: queryables,
        })
    }

    /// The next publication (`None`: the session closed).
    pub async fn next(&mut self) -> Option<Arrival> {
        self.rx.recv().await
    }
}
