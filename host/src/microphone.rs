//! A local microphone through cpal, delivering 16 kHz mono i16 hops — the same input the MCU
//! gets from its microphone — so `avp listen --audio` runs the identical front end.

use cpal::traits::{DeviceTrait, HostTrait, StreamTrait};
use rubato::{FftFixedIn, Resampler};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};

/// Why the microphone could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum MicrophoneError {
    /// No input device with that name (bad input: the list of names is included).
    #[error("no audio input device named {name:?}; available: {available}")]
    NoSuchDevice { name: String, available: String },
    /// The system has no default input device.
    #[error("no default audio input device (is a microphone attached and ALSA configured?)")]
    NoDefault,
    /// cpal refused the device.
    #[error("cannot open audio input {name:?}: {reason}")]
    Open { name: String, reason: String },
}

/// A running capture; dropping it stops the stream.
pub struct Microphone {
    _stream: cpal::Stream,
    samples: Receiver<Vec<f32>>,
    resampler: Option<FftFixedIn<f32>>,
    pending: Vec<f32>,
    out: Vec<i16>,
    /// The device's name.
    pub name: String,
    /// The device's native rate.
    pub rate_hz: u32,
}

impl Microphone {
    /// Opens `name`, or the default input device when `name` is empty.
    pub fn open(name: &str) -> Result<Self, MicrophoneError> {
        // ALSA prints its own diagnostics on stderr while probing; our error says it in one line.
        let device = with_stderr_silenced(|| pick_device(name))?;
        let name = device.name().unwrap_or_else(|_| "unnamed".into());
        let open_err = |reason: String| MicrophoneError::Open {
            name: name.clone(),
            reason,
        };
        let config = with_stderr_silenced(|| device.default_input_config())
            .map_err(|e| open_err(e.to_string()))?;
        let rate_hz = config.sample_rate().0;
        let channels = usize::from(config.channels()).max(1);
        let (tx, samples) = sync_channel::<Vec<f32>>(64);
        let stream = with_stderr_silenced(|| build_stream(&device, &config, channels, tx))
            .map_err(open_err)?;
        stream.play().map_err(|e| MicrophoneError::Open {
            name: name.clone(),
            reason: e.to_string(),
        })?;
        let resampler = (rate_hz != avp_edge::SAMPLE_RATE_HZ)
            .then(|| {
                FftFixedIn::new(
                    rate_hz as usize,
                    avp_edge::SAMPLE_RATE_HZ as usize,
                    480,
                    1,
                    1,
                )
            })
            .transpose()
            .map_err(|e| MicrophoneError::Open {
                name: name.clone(),
                reason: e.to_string(),
            })?;
        Ok(Self {
            _stream: stream,
            samples,
            resampler,
            pending: Vec::new(),
            out: Vec::new(),
            name,
            rate_hz,
        })
    }

    /// Waits up to `timeout` for audio and returns every complete 160-sample hop so far.
    pub fn hops(&mut self, timeout: std::time::Duration) -> Vec<[i16; avp_edge::HOP_LEN]> {
        if let Ok(block) = self.samples.recv_timeout(timeout) {
            self.take(block);
            while let Ok(block) = self.samples.try_recv() {
                self.take(block);
            }
        }
        let whole = self.out.len() / avp_edge::HOP_LEN * avp_edge::HOP_LEN;
        let hops = self.out[..whole]
            .chunks_exact(avp_edge::HOP_LEN)
            .filter_map(|c| <[i16; avp_edge::HOP_LEN]>::try_from(c).ok())
            .collect();
        self.out.drain(..whole);
        hops
    }

    fn take(&mut self, block: Vec<f32>) {
        let Some(resampler) = self.resampler.as_mut() else {
            self.out.extend(block.iter().map(|&x| to_i16(x)));
            return;
        };
        self.pending.extend(block);
        while self.pending.len() >= resampler.input_frames_next() {
            let chunk: Vec<f32> = self
                .pending
                .drain(..resampler.input_frames_next())
                .collect();
            if let Ok(out) = resampler.process(&[chunk], None) {
                self.out.extend(out[0].iter().map(|&x| to_i16(x)));
            }
        }
    }
}

/// Runs `f` with file descriptor 2 pointed at /dev/null.
fn with_stderr_silenced<T>(f: impl FnOnce() -> T) -> T {
    use std::os::fd::AsRawFd;
    let Ok(null) = std::fs::OpenOptions::new().write(true).open("/dev/null") else {
        return f();
    };
    // SAFETY: dup/dup2 on fd 2 and descriptors we own; fd 2 is restored before returning.
    let saved = unsafe { libc::dup(2) };
    if saved < 0 {
        return f();
    }
    unsafe { libc::dup2(null.as_raw_fd(), 2) };
    let out = f();
    unsafe {
        libc::dup2(saved, 2);
        libc::close(saved);
    }
    out
}

fn to_i16(x: f32) -> i16 {
    (x * 32768.0).round().clamp(-32768.0, 32767.0) as i16
}

fn pick_device(name: &str) -> Result<cpal::Device, MicrophoneError> {
    let host = cpal::default_host();
    if name.is_empty() {
        return host
            .default_input_device()
            .ok_or(MicrophoneError::NoDefault);
    }
    let devices: Vec<cpal::Device> = host
        .input_devices()
        .map(|d| d.collect())
        .unwrap_or_default();
    let names: Vec<String> = devices.iter().filter_map(|d| d.name().ok()).collect();
    devices
        .into_iter()
        .find(|d| d.name().is_ok_and(|n| n == name))
        .ok_or_else(|| MicrophoneError::NoSuchDevice {
            name: name.into(),
            available: if names.is_empty() {
                "none".into()
            } else {
                names.join(", ")
            },
        })
}

/// A stream that downmixes to mono f32 and hands blocks to `tx` (dropping them, never
/// blocking the audio thread, if the reader falls behind).
fn build_stream(
    device: &cpal::Device,
    config: &cpal::SupportedStreamConfig,
    channels: usize,
    tx: SyncSender<Vec<f32>>,
) -> Result<cpal::Stream, String> {
    let err = |e| tracing::warn!("audio input error: {e}");
    let stream_config = config.config();
    let result = match config.sample_format() {
        cpal::SampleFormat::F32 => device.build_input_stream(
            &stream_config,
            move |data: &[f32], _: &_| {
                let _ = tx.try_send(downmix(data, channels, |x| x));
            },
            err,
            None,
        ),
        cpal::SampleFormat::I16 => device.build_input_stream(
            &stream_config,
            move |data: &[i16], _: &_| {
                let _ = tx.try_send(downmix(data, channels, |x| f32::from(x) / 32768.0));
            },
            err,
            None,
        ),
        other => return Err(format!("unsupported sample format {other:?}")),
    };
    result.map_err(|e| e.to_string())
}

fn downmix<T: Copy>(data: &[T], channels: usize, to_f32: impl Fn(T) -> f32) -> Vec<f32> {
    data.chunks_exact(channels)
        .map(|frame| frame.iter().map(|&s| to_f32(s)).sum::<f32>() / channels as f32)
        .collect()
}
