//! Seeded initialisation: every variable of a `VarMap`, in sorted name order, from one RNG,
//! so a seed names one starting point. What each variable gets is the model's rule
//! (`train`'s policy init, `train-encoder`'s ViT init); the walk and the sampling are here.

use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_distr::Distribution;

/// What one variable starts as.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Fill {
    Zeros,
    Ones,
    /// N(0, std²).
    Normal(f64),
    /// U(−bound, bound).
    Uniform(f64),
}

/// Sets every variable of `varmap` to what `rule(name, dims, dims_of)` picks (`dims_of`
/// gives another variable's shape, e.g. a bias's weight for its fan-in).
pub fn seeded(
    varmap: &VarMap,
    seed: u64,
    rule: impl Fn(&str, &[usize], &dyn Fn(&str) -> Option<Vec<usize>>) -> Fill,
) -> Result<()> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let data = varmap.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let dims_of = |n: &str| data.get(n).map(|v| v.dims().to_vec());
    for name in names {
        let var: &Var = &data[name];
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let values: Vec<f32> = match rule(name, shape.dims(), &dims_of) {
            Fill::Zeros => vec![0.0; n],
            Fill::Ones => vec![1.0; n],
            Fill::Normal(std) => {
                let d = rand_distr::Normal::new(0.0, std).map_err(candle_core::Error::wrap)?;
                (0..n).map(|_| d.sample(&mut rng) as f32).collect()
            }
            Fill::Uniform(bound) => {
                let d =
                    rand_distr::Uniform::new(-bound, bound).map_err(candle_core::Error::wrap)?;
                (0..n).map(|_| d.sample(&mut rng) as f32).collect()
            }
        };
        var.set(&Tensor::from_vec(values, shape, var.device())?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn vars() -> VarMap {
        let vm = VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        vb.get((64, 32), "a.weight").unwrap();
        vb.get(64, "a.bias").unwrap();
        vm
    }

    fn values(vm: &VarMap, name: &str) -> Vec<f32> {
        let data = vm.data().lock().unwrap();
        data[name].flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn a_seed_names_one_start_and_rules_pick_per_variable() {
        let rule = |name: &str, _: &[usize], dims_of: &dyn Fn(&str) -> Option<Vec<usize>>| {
            if name.ends_with("bias") {
                let fan_in = dims_of("a.weight").unwrap()[1] as f64;
                Fill::Uniform(fan_in.powf(-0.5))
            } else {
                Fill::Normal(0.02)
            }
        };
        let (a, b, c) = (vars(), vars(), vars());
        seeded(&a, 7, rule).unwrap();
        seeded(&b, 7, rule).unwrap();
        seeded(&c, 8, rule).unwrap();
        assert_eq!(values(&a, "a.weight"), values(&b, "a.weight"));
        assert_ne!(values(&a, "a.weight"), values(&c, "a.weight"));
        let bias = values(&a, "a.bias");
        assert!(bias.iter().all(|v| v.abs() <= 32f32.powf(-0.5)));
        assert!(
            bias.iter().any(|v| v.abs() > 0.05),
            "not the N(0, 0.02) of the weights"
        );
        let w = values(&a, "a.weight");
        let std = (w.iter().map(|v| v * v).sum::<f32>() / w.len() as f32).sqrt();
        assert!((std - 0.02).abs() < 0.003, "{std}");
    }
}
