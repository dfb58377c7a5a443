use candle_core::{Device, Tensor};
use herd_core::Space;
use herd_core::policy::lstm::LstmPointwise;
use herd_core::policy::*;
use rand::SeedableRng;
use std::time::Instant;
fn main() {
    let hd = 64;
    let b = 256;
    let spec = PolicySpec {
        hidden: vec![],
        recurrent: Some(RecurrentSpec { kind: RecurrentKind::Lstm, hidden: hd }),
        ..PolicySpec::new(4, Space::Discrete { n: 2 })
    };
    let p = ActorCritic::new(spec, 0).unwrap();
    let obs: Vec<f32> = (0..b * 4).map(|i| (i % 13) as f32 * 0.05 - 0.3).collect();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(0);
    let mut out = ActBatch::default();
    for _ in 0..100 {
        p.act(&obs, &mut rng, false, &mut out).unwrap();
    }
    let t = Instant::now();
    for _ in 0..1000 {
        p.act(&obs, &mut rng, false, &mut out).unwrap();
    }
    println!("act {:.1} us", t.elapsed().as_secs_f64() * 1e3);
    let h = Tensor::zeros((b, hd), candle_core::DType::F32, &Device::Cpu).unwrap();
    let w = Tensor::zeros((4 * hd, hd), candle_core::DType::F32, &Device::Cpu).unwrap();
    let t = Instant::now();
    for _ in 0..1000 {
        let _ = h.matmul(&w.t().unwrap()).unwrap();
    }
    println!("matmul h·Wᵀ {:.1} us", t.elapsed().as_secs_f64() * 1e3);
    let wt = w.t().unwrap().contiguous().unwrap();
    let t = Instant::now();
    for _ in 0..1000 {
        let _ = h.matmul(&wt).unwrap();
    }
    println!("matmul h·W(contig) {:.1} us", t.elapsed().as_secs_f64() * 1e3);
    let g = Tensor::zeros((b, 4 * hd), candle_core::DType::F32, &Device::Cpu).unwrap();
    let t = Instant::now();
    for _ in 0..1000 {
        let _ = g.apply_op2(&h, LstmPointwise).unwrap();
    }
    println!("pointwise {:.1} us", t.elapsed().as_secs_f64() * 1e3);
    let t = Instant::now();
    for _ in 0..1000 {
        let _ = (&g + &g).unwrap();
    }
    println!("add {:.1} us", t.elapsed().as_secs_f64() * 1e3);
}
