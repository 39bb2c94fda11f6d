//! Proves the libtorch set-up end to end: a small network learns and survives a save/load.
use tch::{nn, nn::Module, nn::OptimizerConfig, Device, Kind, Tensor};

fn regression_data() -> (Tensor, Tensor) {
    tch::manual_seed(0);
    let x = Tensor::randn([256, 4], (Kind::Float, Device::Cpu));
    let w = Tensor::from_slice(&[1.5f32, -2.0, 0.5, 3.0]).view([4, 1]);
    let y = x.matmul(&w).sin();
    (x, y)
}

fn mlp(vs: &nn::Path) -> impl Module {
    nn::seq()
        .add(nn::linear(vs / "l1", 4, 32, Default::default()))
        .add_fn(|x| x.relu())
        .add(nn::linear(vs / "l2", 32, 1, Default::default()))
}

#[test]
fn small_network_loss_falls_and_weights_round_trip() {
    let (x, y) = regression_data();
    let vs = nn::VarStore::new(Device::Cpu);
    let net = mlp(&vs.root());
    let mut opt = nn::Adam::default().build(&vs, 1e-2).unwrap();
    let loss = |net: &dyn Module| net.forward(&x).mse_loss(&y, tch::Reduction::Mean);
    let first = loss(&net).double_value(&[]);
    for _ in 0..200 {
        opt.backward_step(&loss(&net));
    }
    let last = loss(&net).double_value(&[]);
    assert!(last < 0.2 * first, "loss did not fall: {first} -> {last}");

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mlp.safetensors");
    vs.save(&path).unwrap();
    let mut restored = nn::VarStore::new(Device::Cpu);
    let net2 = mlp(&restored.root());
    restored.load(&path).unwrap();
    let a = net.forward(&x);
    let b = net2.forward(&x);
    assert_eq!(a.to_kind(Kind::Float), b.to_kind(Kind::Float));
}
