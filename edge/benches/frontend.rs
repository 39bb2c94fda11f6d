//! Host cost of the whole per-hop pipeline: `FrontEnd::push_hop` (framing, window, FFT,
//! power, mel, dB, onset, quantisation) on a warm stream.

use std::hint::black_box;

use avp_edge::{FrontEnd, HOP_LEN};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

/// 1 s of a tone plus pseudo-random noise, cut into hops.
fn hops() -> Vec<[i16; HOP_LEN]> {
    let mut x = 0x1234_5678u32;
    let pcm: Vec<i16> = (0..16_000)
        .map(|i| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            let tone = 6000.0 * (f64::from(i) * 0.13).sin();
            (tone + f64::from((x >> 21) as i32 - 1024)) as i16
        })
        .collect();
    pcm.chunks_exact(HOP_LEN)
        .map(|h| h.try_into().unwrap())
        .collect()
}

fn push_hop(c: &mut Criterion) {
    let hops = hops();
    let mut fe = FrontEnd::new();
    // Warm the stream so that every measured call produces a frame.
    for hop in &hops[..4] {
        fe.push_hop(hop);
    }
    let mut group = c.benchmark_group("frontend");
    group.throughput(Throughput::Elements(1));
    let mut i = 0;
    group.bench_function("push_hop", |b| {
        b.iter(|| {
            i = (i + 1) % hops.len();
            black_box(fe.push_hop(black_box(&hops[i])))
        })
    });
    group.finish();
}

criterion_group!(benches, push_hop);
criterion_main!(benches);
