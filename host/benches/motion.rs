//! `cargo bench -p avp-host --bench motion`: the jerk at chunk boundaries with Ruckig vs raw
//! linear interpolation (printed once), and criterion timings of one smoother step while
//! tracking and of accepting a chunk.

use std::hint::black_box;

use avp_host::motion::bench::{boundary_jerk, demo_pose, scenario_chunks, step_cost, Scenario};
use avp_host::motion::{Seconds, Smoother, SmootherConfig};
use criterion::{criterion_group, criterion_main, Criterion};

fn figures(c: &mut Criterion) {
    let scenario = Scenario::default();
    println!("{}", boundary_jerk(&scenario));
    println!("{}", step_cost(&scenario, 3));

    let chunks = scenario_chunks(&scenario, 8);
    c.bench_function("smoother step (tracking, 1 kHz)", |b| {
        let start = demo_pose(0.1);
        let mut s = Smoother::new(SmootherConfig::default(), Seconds(0.0), start).unwrap();
        let mut k = 0u64;
        b.iter(|| {
            k += 1;
            // A new chunk every 800 steps: the scenario's chunks in a loop, re-stamped to now.
            if k % 800 == 1 {
                let j = (k / 800) as usize % chunks.len();
                let (arrival, chunk) = &chunks[j];
                let shift = k as f64 * 1e-3 - arrival.0;
                let mut chunk = chunk.clone();
                chunk.actions.iter_mut().for_each(|a| a.t.0 += shift);
                let _ = s.set_chunk(&chunk);
            }
            black_box(s.step(Seconds(k as f64 * 1e-3)))
        })
    });
    c.bench_function("smoother set_chunk (9 actions)", |b| {
        let start = demo_pose(0.1);
        let mut s = Smoother::new(SmootherConfig::default(), Seconds(0.0), start).unwrap();
        b.iter(|| black_box(s.set_chunk(&chunks[0].1)))
    });
}

criterion_group!(benches, figures);
criterion_main!(benches);
