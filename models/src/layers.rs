//! Layer constructors with PyTorch's default initialisation (weights and biases uniform in
//! ±1/√fan_in), which Diffusion Policy / DP3 train from; tch's own defaults are √6 times wider
//! for weights and zero for convolution biases.
use tch::nn::{self, init::FanInOut, init::NonLinearity, init::NormalOrUniform, Init};

const TORCH_WEIGHT_INIT: Init = Init::Kaiming {
    dist: NormalOrUniform::Uniform,
    fan: FanInOut::FanIn,
    // kaiming_uniform(a = √5): gain √(2 / (1 + 5)) = 1/√3, bound gain·√(3/fan_in) = 1/√fan_in.
    non_linearity: NonLinearity::ExplicitGain(0.577_350_269_189_625_8),
};

fn bias_init(fan_in: i64) -> Init {
    let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// `nn.Linear(input, output)`.
pub fn linear<'a>(
    p: impl std::borrow::Borrow<nn::Path<'a>>,
    input: i64,
    output: i64,
) -> nn::Linear {
    let cfg = nn::LinearConfig {
        ws_init: TORCH_WEIGHT_INIT,
        bs_init: Some(bias_init(input)),
        bias: true,
    };
    nn::linear(p, input, output, cfg)
}

/// `nn.Conv1d(input, output, kernel, stride, padding)`.
pub fn conv1d<'a>(
    p: impl std::borrow::Borrow<nn::Path<'a>>,
    input: i64,
    output: i64,
    kernel: i64,
    stride: i64,
    padding: i64,
) -> nn::Conv1D {
    let cfg = nn::ConvConfig {
        stride,
        padding,
        ws_init: TORCH_WEIGHT_INIT,
        bs_init: bias_init(input * kernel),
        ..Default::default()
    };
    nn::conv1d(p, input, output, kernel, cfg)
}

/// `nn.ConvTranspose1d(channels, channels, kernel, stride, padding)` (PyTorch's fan-in of a
/// transposed convolution is out_channels·kernel).
pub fn conv_transpose1d<'a>(
    p: impl std::borrow::Borrow<nn::Path<'a>>,
    input: i64,
    output: i64,
    kernel: i64,
    stride: i64,
    padding: i64,
) -> nn::ConvTranspose1D {
    let cfg = nn::ConvTransposeConfig {
        stride,
        padding,
        ws_init: TORCH_WEIGHT_INIT,
        bs_init: bias_init(output * kernel),
        ..Default::default()
    };
    nn::conv_transpose1d(p, input, output, kernel, cfg)
}
