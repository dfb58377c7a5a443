//! The convolution and max-pool kernels the torsos are built from, one layer at a time:
//! against PyTorch (`reference/conv_layer_cases.json`, float64 autograd, `reference/make_conv.py`:
//! every layer geometry of the three torsos, the ReLU read on the input and applied to the
//! output, fields crossing the padding, rows spanning several chunks and thread groups) and
//! against central finite differences.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use candle_core::{DType, Device, Tensor, Var};
use herd_core::policy::conv2d::{Conv2dParams, conv2d_nhwc};
use herd_core::policy::max_pool::MaxPool2d;

fn tensor(v: &serde_json::Value) -> Tensor {
    let (shape, data) = common::b64_tensor(v);
    Tensor::from_vec(data.into_iter().map(|x| x as f32).collect::<Vec<_>>(), shape, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f64> {
    t.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap()
}

/// Every case of the file: outputs and the gradients of Σ g·out with respect to x, the
/// weight and the bias (the pool: x), within float32 rounding of PyTorch's float64.
#[test]
fn layers_match_pytorch_values_and_gradients() {
    let doc = common::load("conv_layer_cases.json");
    let cases = common::cases(&doc);
    let mut failures = Vec::new();
    let mut ops = std::collections::BTreeSet::new();
    let mut check = |ci: usize, what: &str, got: Vec<f64>, want: Vec<f64>, tol: f64| {
        if got.len() != want.len() {
            failures.push(format!("case {ci} {what}: {} values, want {}", got.len(), want.len()));
            return;
        }
        if let Some((i, (g, w))) =
            got.iter().zip(&want).enumerate().find(|(_, (g, w))| (*g - *w).abs() > tol * (1.0 + w.abs()))
        {
            failures.push(format!("case {ci} {what}[{i}]: {g} vs PyTorch {w}"));
        }
    };
    for (ci, c) in cases.iter().enumerate() {
        let op = c["op"].as_str().unwrap();
        ops.insert(op.to_string());
        let x = Var::from_tensor(&tensor(&c["x"])).unwrap();
        let g = tensor(&c["grad_output"]);
        let stride = c["stride"].as_u64().unwrap() as usize;
        let padding = c["padding"].as_u64().unwrap() as usize;
        match op {
            "conv2d" => {
                let w = Var::from_tensor(&tensor(&c["weight"])).unwrap();
                let b = Var::from_tensor(&tensor(&c["bias"])).unwrap();
                let p = Conv2dParams {
                    stride,
                    padding,
                    relu_input: c["relu_input"].as_bool().unwrap(),
                    relu_output: c["relu_output"].as_bool().unwrap(),
                };
                let y = conv2d_nhwc(x.as_tensor(), w.as_tensor(), b.as_tensor(), p).unwrap();
                let grads = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
                check(ci, "output", values(&y), common::b64_tensor(&c["output"]).1, 1e-4);
                for (v, name) in [(&x, "grad_x"), (&w, "grad_weight"), (&b, "grad_bias")] {
                    let got = grads.get(v.as_tensor()).map(values).unwrap_or_default();
                    check(ci, name, got, common::b64_tensor(&c[name]).1, 2e-4);
                }
            }
            "max_pool2d" => {
                let kernel = c["kernel"].as_u64().unwrap() as usize;
                let pool = MaxPool2d { kernel, stride, padding };
                let y = pool.forward(x.as_tensor()).unwrap();
                let grads = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
                check(ci, "output", values(&y), common::b64_tensor(&c["output"]).1, 0.0);
                let got = grads.get(x.as_tensor()).map(values).unwrap_or_default();
                check(ci, "grad_x", got, common::b64_tensor(&c["grad_x"]).1, 1e-6);
            }
            other => panic!("case {ci}: unknown op {other}"),
        }
    }
    assert_eq!(ops.into_iter().collect::<Vec<_>>(), ["conv2d", "max_pool2d"], "the file must cover both ops");
    common::report(&failures, cases.len());
}

/// The convolution's gradients with respect to its input, weight and bias against central
/// differences of Σ g·out, every element, for each ReLU placement. The convolution is linear
/// in each argument, so away from ReLU kinks the differences are exact up to rounding; a few
/// elements within a step of a kink may differ (at most 1 %).
#[test]
fn conv_gradients_match_finite_differences() {
    let dev = Device::Cpu;
    let (n, h, w, cin, cout, k) = (2, 6, 5, 3, 4, 3);
    let val = |len: usize, seed: usize| -> Vec<f32> {
        (0..len).map(|i| (((i + 1) * (seed * 7 + 13) * 7919) % 997) as f32 / 498.5 - 1.0).collect()
    };
    for (stride, padding) in [(1, 1), (2, 0), (2, 1)] {
        for (relu_input, relu_output) in [(false, false), (true, false), (false, true)] {
            let p = Conv2dParams { stride, padding, relu_input, relu_output };
            let mut data = [val(n * h * w * cin, 1), val(cout * cin * k * k, 2), val(cout, 3)];
            let shapes = [vec![n, h, w, cin], vec![cout, cin, k, k], vec![cout]];
            let make = |data: &[Vec<f32>; 3]| -> [Var; 3] {
                std::array::from_fn(|i| Var::from_vec(data[i].clone(), shapes[i].clone(), &dev).unwrap())
            };
            let vars = make(&data);
            let out = conv2d_nhwc(vars[0].as_tensor(), vars[1].as_tensor(), vars[2].as_tensor(), p).unwrap();
            let g = Tensor::from_vec(val(out.elem_count(), 4), out.shape(), &dev).unwrap();
            let loss = |data: &[Vec<f32>; 3]| -> f64 {
                let v = make(data);
                let y = conv2d_nhwc(v[0].as_tensor(), v[1].as_tensor(), v[2].as_tensor(), p).unwrap();
                f64::from((&y * &g).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
            };
            let grads = (&out * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let eps = 1e-2f32;
            let (mut checked, mut bad) = (0usize, Vec::new());
            for a in 0..3 {
                let analytic = values(grads.get(vars[a].as_tensor()).unwrap());
                for i in 0..data[a].len() {
                    let base = data[a][i];
                    data[a][i] = base + eps;
                    let up = loss(&data);
                    data[a][i] = base - eps;
                    let down = loss(&data);
                    data[a][i] = base;
                    let numeric = (up - down) / (2.0 * f64::from(eps));
                    checked += 1;
                    if (numeric - analytic[i]).abs() > 2e-3 + 1e-2 * analytic[i].abs() {
                        bad.push(format!("arg {a}[{i}]: {} vs {numeric}", analytic[i]));
                    }
                }
            }
            assert!(
                bad.len() * 100 <= checked,
                "{p:?}: {} of {checked} differ:\n{}",
                bad.len(),
                bad.join("\n")
            );
        }
    }
}

/// The pool's input gradient against central differences, every element: with distinct values
/// spaced wider than the step, no window's maximum changes hands, so every element agrees.
#[test]
fn pool_gradient_matches_finite_differences() {
    let dev = Device::Cpu;
    let (n, h, w, c) = (2, 7, 6, 3);
    let len = n * h * w * c;
    let mut x: Vec<f32> = (0..len).map(|i| ((i * 37) % len) as f32 * 0.1).collect();
    let g =
        Tensor::from_vec((0..len).map(|i| (i % 7) as f32 - 3.0).collect::<Vec<f32>>(), len, &dev).unwrap();
    let pool = MaxPool2d::IMPALA;
    let var = Var::from_vec(x.clone(), (n, h, w, c), &dev).unwrap();
    let y = pool.forward(var.as_tensor()).unwrap();
    let g = g.narrow(0, 0, y.elem_count()).unwrap().reshape(y.shape()).unwrap();
    let grads = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
    let analytic = values(grads.get(var.as_tensor()).unwrap());
    let loss = |x: &[f32]| -> f64 {
        let t = Tensor::from_vec(x.to_vec(), (n, h, w, c), &dev).unwrap();
        let y = pool.forward(&t).unwrap();
        f64::from((&y * &g).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
    };
    let eps = 0.01f32;
    for i in 0..len {
        let base = x[i];
        x[i] = base + eps;
        let up = loss(&x);
        x[i] = base - eps;
        let down = loss(&x);
        x[i] = base;
        let numeric = (up - down) / (2.0 * f64::from(eps));
        assert!((numeric - analytic[i]).abs() < 1e-2, "x[{i}]: backward {} vs {numeric}", analytic[i]);
    }
}
