use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use slotscope_core::policy::{GoalMode, Policy, PolicyConfig, PolicyInputs};
fn main() {
    let dev = Device::Cpu;
    let cfg = PolicyConfig::paper(GoalMode::TwoDExact);
    let vm = VarMap::new();
    let p = Policy::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let b = 32;
    let x = PolicyInputs {
        visual: Tensor::randn(0f32, 1.0, (b, 5, 14, 256), &dev).unwrap(),
        proprio: Tensor::randn(0f32, 1.0, (b, 5, 7), &dev).unwrap(),
        goal: Some(Tensor::rand(0f32, 1.0, (b, 5, 4), &dev).unwrap()),
    };
    let y = Tensor::rand(0f32, 1.0, (b, 10, 8), &dev).unwrap();
    let mut opt = candle_nn::AdamW::new(
        vm.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 1e-4,
            ..Default::default()
        },
    )
    .unwrap();
    let n: usize = std::env::var("N")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    for i in 0..n + 2 {
        let t0 = std::time::Instant::now();
        let out = p.forward(&x, true).unwrap();
        let t1 = t0.elapsed();
        let loss = candle_nn::loss::mse(&out, &y).unwrap();
        let g = loss.backward().unwrap();
        let t2 = t0.elapsed();
        opt.step(&g).unwrap();
        let t3 = t0.elapsed();
        if i >= 2 {
            println!(
                "fwd {:.0} ms, bwd {:.0} ms, opt {:.0} ms",
                t1.as_secs_f64() * 1e3,
                (t2 - t1).as_secs_f64() * 1e3,
                (t3 - t2).as_secs_f64() * 1e3
            );
        }
    }
}
