//! Benchmarks of the hot path: the QP solve, the event-triggered bounds and the reference.
//! Run: `cargo bench -p mergebed-common --bench control`.

use criterion::{criterion_group, criterion_main, Criterion};
use mergebed_common::dynamics::State;
use mergebed_common::event::{merge_bound, rear_bound, StateBox};
use mergebed_common::model::Model;
use mergebed_common::ocbf::{decide_event, plain_input, Neighbours};
use mergebed_common::qp::{solve_exact, QpSolver, Solver};
use mergebed_common::reference::{Reference, Target};
use mergebed_common::scenario::Minima;
use mergebed_common::scenario::QpBackend;
use std::hint::black_box;

fn lab_model(minima: Minima) -> Model {
    let s = mergebed_common::testing::lab5();
    let mut m = Model::from_scenario(&s);
    m.minima = minima;
    m
}

fn bench(c: &mut Criterion) {
    let m = lab_model(Minima::Joint);
    let me = State::new(1.2, 0.6);
    let nb = Neighbours {
        leader: Some(State::new(2.1, 0.55)),
        merge: Some(State::new(2.0, 0.7)),
    };
    let target = Target {
        u_ref: 0.4,
        v_ref: 0.7,
    };
    let input = plain_input(me, &nb, target, &m);
    let mut solver = QpSolver::new();
    // Vary u_ref a little so that each solve is a fresh instance, as in a run.
    let mut k = 0u32;
    c.bench_function("qp_solve (clarabel, reused setup)", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            let mut inp = input;
            inp.u_ref = 0.4 + 1e-3 * (k % 100) as f64;
            black_box(solver.solve(black_box(&inp)))
        })
    });
    type Change = fn(&mut clarabel::solver::DefaultSettings<f64>);
    let variants: Vec<(&str, Change)> = vec![
        ("with equilibration", |s| s.equilibrate_enable = true),
        ("with iterative refinement", |s| {
            s.iterative_refinement_enable = true
        }),
        ("tolerances 1e-8 (clarabel's default)", |s| {
            s.tol_gap_abs = 1e-8;
            s.tol_gap_rel = 1e-8;
            s.tol_feas = 1e-8;
        }),
    ];
    for (name, change) in variants {
        let mut settings = QpSolver::default_settings();
        change(&mut settings);
        let mut variant = QpSolver::with_settings(settings);
        c.bench_function(&format!("qp_solve variant: {name}"), |b| {
            b.iter(|| {
                k = k.wrapping_add(1);
                let mut inp = input;
                inp.u_ref = 0.4 + 1e-3 * (k % 100) as f64;
                black_box(variant.solve(black_box(&inp)))
            })
        });
    }
    c.bench_function("qp_solve (exact, closed form)", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            let mut inp = input;
            inp.u_ref = 0.4 + 1e-3 * (k % 100) as f64;
            black_box(solve_exact(black_box(&inp)))
        })
    });
    c.bench_function("qp_solve (clarabel, fresh setup)", |b| {
        b.iter(|| black_box(QpSolver::new().solve(black_box(&input))))
    });
    let half = m.guard_box();
    let own = StateBox::own(me, half, &m);
    let lead = StateBox::around(nb.leader.unwrap(), half, &m);
    let other = StateBox::around(nb.merge.unwrap(), half, &m);
    for minima in [Minima::ComponentWise, Minima::Joint] {
        let mm = lab_model(minima);
        c.bench_function(&format!("event_bounds ({minima:?})"), |b| {
            b.iter(|| {
                black_box(rear_bound(black_box(&own), black_box(&lead), &mm));
                black_box(merge_bound(black_box(&own), black_box(&other), &mm))
            })
        });
    }
    for (name, backend) in [
        ("exact", QpBackend::Exact),
        ("clarabel", QpBackend::Clarabel),
    ] {
        let mut solver = Solver::new(backend, false);
        c.bench_function(
            &format!("event_decision (sign QP + event QP, {name})"),
            |b| b.iter(|| black_box(decide_event(&mut solver, black_box(me), &nb, target, &m))),
        );
    }
    c.bench_function("reference (closed form, full scale)", |b| {
        b.iter(|| {
            black_box(Reference::new(
                black_box(12.0),
                black_box(20.0),
                400.0,
                1.92,
            ))
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
