//! Per-stage cost hooks: a board that wants a breakdown of the per-hop cost passes a
//! [`StageTimer`] that reads its cycle counter; everyone else passes `()`, which compiles
//! to nothing.

/// The stages of one hop, in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Buffer shift and Hann window.
    Window,
    /// 512-point real FFT and power spectrum.
    Fft,
    /// Mel filterbank and dB.
    Mel,
    /// Onset strength and peak picking.
    Onset,
    /// 8-bit quantisation of the mel values.
    Quantise,
    /// postcard + CRC-32C + COBS into the output queue.
    Encode,
}

impl Stage {
    /// Every stage, in pipeline order.
    pub const ALL: [Stage; 6] = [
        Stage::Window,
        Stage::Fft,
        Stage::Mel,
        Stage::Onset,
        Stage::Quantise,
        Stage::Encode,
    ];

    /// Lower-case name, for reports.
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Window => "window",
            Stage::Fft => "fft",
            Stage::Mel => "mel",
            Stage::Onset => "onset",
            Stage::Quantise => "quantise",
            Stage::Encode => "encode",
        }
    }
}

/// Told when each stage ends (the first stage starts when the hop is handed over).
pub trait StageTimer {
    /// `stage` just finished.
    fn end(&mut self, stage: Stage);
}

impl StageTimer for () {
    #[inline(always)]
    fn end(&mut self, _stage: Stage) {}
}
