//! Reading audio files for the edge front end: any WAV (sample rate, channels, bit depth)
//! becomes 16 kHz mono i16, the format the microphone path delivers on the MCU.

use rubato::{FftFixedIn, Resampler};
use std::path::Path;
use thiserror::Error;

/// Why an audio file could not be used. Every variant is bad user input.
#[derive(Debug, Error)]
pub enum AudioFileError {
    #[error("cannot open {path}: {source}")]
    Open {
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is not a readable WAV file: {reason}")]
    NotWav { path: String, reason: String },
    #[error("{path} is truncated: its header promises more samples than the file holds")]
    Truncated { path: String },
    #[error("{path} holds no audio samples")]
    Empty { path: String },
    #[error("cannot resample {path} from {rate} Hz: {reason}")]
    Resample {
        path: String,
        rate: u32,
        reason: String,
    },
}

/// Mono samples in [-1, 1) at `rate` Hz.
struct MonoF64 {
    rate: u32,
    samples: Vec<f64>,
}

/// Loads `path` and returns 16 kHz mono i16 PCM.
pub fn load_pcm16k(path: &Path) -> Result<Vec<i16>, AudioFileError> {
    let name = path.display().to_string();
    let mono = read_mono(path, &name)?;
    let resampled = resample(&mono, avp_edge::SAMPLE_RATE_HZ, &name)?;
    Ok(resampled.iter().map(|&x| to_i16(x)).collect())
}

fn read_mono(path: &Path, name: &str) -> Result<MonoF64, AudioFileError> {
    let file = std::fs::File::open(path).map_err(|source| AudioFileError::Open {
        path: name.to_owned(),
        source,
    })?;
    let reader = hound::WavReader::new(std::io::BufReader::new(file)).map_err(|e| {
        AudioFileError::NotWav {
            path: name.to_owned(),
            reason: e.to_string(),
        }
    })?;
    let spec = reader.spec();
    let interleaved = read_samples(reader, name)?;
    let channels = usize::from(spec.channels.max(1));
    let samples: Vec<f64> = interleaved
        .chunks_exact(channels)
        .map(|frame| frame.iter().sum::<f64>() / channels as f64)
        .collect();
    if samples.is_empty() {
        return Err(AudioFileError::Empty {
            path: name.to_owned(),
        });
    }
    Ok(MonoF64 {
        rate: spec.sample_rate,
        samples,
    })
}

/// All samples as f64 in [-1, 1), whatever the stored format.
fn read_samples<R: std::io::Read>(
    mut reader: hound::WavReader<R>,
    name: &str,
) -> Result<Vec<f64>, AudioFileError> {
    let spec = reader.spec();
    let expected = reader.len() as usize;
    let map_err = |e: hound::Error| match e {
        // hound reports a sample cut short by the end of the file as this I/O error.
        hound::Error::IoError(ref io)
            if io.kind() == std::io::ErrorKind::UnexpectedEof
                || io.to_string().contains("enough bytes") =>
        {
            AudioFileError::Truncated {
                path: name.to_owned(),
            }
        }
        other => AudioFileError::NotWav {
            path: name.to_owned(),
            reason: other.to_string(),
        },
    };
    let samples: Vec<f64> = match spec.sample_format {
        hound::SampleFormat::Float => reader
            .samples::<f32>()
            .map(|s| s.map(f64::from))
            .collect::<Result<_, _>>()
            .map_err(map_err)?,
        hound::SampleFormat::Int => {
            let scale = 2f64.powi(i32::from(spec.bits_per_sample) - 1);
            reader
                .samples::<i32>()
                .map(|s| s.map(|v| f64::from(v) / scale))
                .collect::<Result<_, _>>()
                .map_err(map_err)?
        }
    };
    if samples.len() < expected {
        return Err(AudioFileError::Truncated {
            path: name.to_owned(),
        });
    }
    Ok(samples)
}

/// Band-limited resampling (rubato's FFT resampler); a no-op at the target rate.
fn resample(mono: &MonoF64, rate_out: u32, name: &str) -> Result<Vec<f64>, AudioFileError> {
    if mono.rate == rate_out {
        return Ok(mono.samples.clone());
    }
    let err = |reason: String| AudioFileError::Resample {
        path: name.to_owned(),
        rate: mono.rate,
        reason,
    };
    let mut resampler = FftFixedIn::<f64>::new(mono.rate as usize, rate_out as usize, 1024, 2, 1)
        .map_err(|e| err(e.to_string()))?;
    let wanted = (mono.samples.len() as u64 * u64::from(rate_out) / u64::from(mono.rate)) as usize;
    let delay = resampler.output_delay();
    let mut out = Vec::with_capacity(wanted + delay + 2048);
    let mut rest = mono.samples.as_slice();
    while out.len() < wanted + delay {
        let need = resampler.input_frames_next();
        let chunk = if rest.len() >= need {
            let (head, tail) = rest.split_at(need);
            rest = tail;
            resampler.process(&[head], None)
        } else {
            // The tail, then zeros, flush the filter's delay.
            let tail = std::mem::take(&mut rest);
            if tail.is_empty() {
                resampler.process_partial(None::<&[&[f64]]>, None)
            } else {
                resampler.process_partial(Some(&[tail]), None)
            }
        }
        .map_err(|e| err(e.to_string()))?;
        out.extend_from_slice(&chunk[0]);
    }
    Ok(out[delay..delay + wanted].to_vec())
}

/// Rounds a [-1, 1) sample to i16 with saturation (resampling can overshoot full scale).
fn to_i16(x: f64) -> i16 {
    (x * 32768.0).round().clamp(-32768.0, 32767.0) as i16
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_wav(path: &Path, spec: hound::WavSpec, frames: usize, f: impl Fn(usize, u16) -> f64) {
        let mut w = hound::WavWriter::create(path, spec).unwrap();
        for i in 0..frames {
            for c in 0..spec.channels {
                let x = f(i, c);
                match (spec.sample_format, spec.bits_per_sample) {
                    (hound::SampleFormat::Float, _) => w.write_sample(x as f32).unwrap(),
                    (_, bits) => {
                        let scale = 2f64.powi(i32::from(bits) - 1);
                        w.write_sample((x * scale).round() as i32).unwrap()
                    }
                }
            }
        }
        w.finalize().unwrap();
    }

    fn spec(rate: u32, channels: u16, bits: u16, float: bool) -> hound::WavSpec {
        hound::WavSpec {
            channels,
            sample_rate: rate,
            bits_per_sample: bits,
            sample_format: if float {
                hound::SampleFormat::Float
            } else {
                hound::SampleFormat::Int
            },
        }
    }

    fn tone(rate: u32, hz: f64) -> impl Fn(usize, u16) -> f64 {
        move |i, _| 0.5 * (2.0 * std::f64::consts::PI * hz * i as f64 / f64::from(rate)).sin()
    }

    /// Amplitude of `hz` in `pcm` by correlation with a sine and cosine.
    fn amplitude_at(pcm: &[i16], hz: f64) -> f64 {
        let (mut s, mut c) = (0.0, 0.0);
        for (i, &x) in pcm.iter().enumerate() {
            let ph = 2.0 * std::f64::consts::PI * hz * i as f64 / 16_000.0;
            s += f64::from(x) * ph.sin();
            c += f64::from(x) * ph.cos();
        }
        2.0 * (s * s + c * c).sqrt() / pcm.len() as f64 / 32768.0
    }

    #[test]
    fn every_format_becomes_16k_mono_with_the_same_tone() {
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            spec(16_000, 1, 16, false),
            spec(44_100, 2, 16, false),
            spec(48_000, 1, 24, false),
            spec(22_050, 2, 32, true),
            spec(8_000, 1, 8, false),
        ];
        for (k, s) in cases.into_iter().enumerate() {
            let path = dir.path().join(format!("{k}.wav"));
            write_wav(
                &path,
                s,
                s.sample_rate as usize,
                tone(s.sample_rate, 1000.0),
            );
            let pcm = load_pcm16k(&path).unwrap();
            assert_eq!(pcm.len(), 16_000, "{s:?}: one second in, one second out");
            let a = amplitude_at(&pcm[2000..14000], 1000.0);
            assert!((a - 0.5).abs() < 0.01, "{s:?}: 1 kHz amplitude {a}");
        }
    }

    #[test]
    fn stereo_is_downmixed_by_averaging() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lr.wav");
        write_wav(&path, spec(16_000, 2, 16, false), 100, |_, c| {
            if c == 0 {
                0.5
            } else {
                0.0
            }
        });
        let pcm = load_pcm16k(&path).unwrap();
        assert!(pcm.iter().all(|&x| x == 8192), "mean of 0.5 and 0");
    }

    #[test]
    fn bad_files_get_typed_errors() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.wav");
        assert!(matches!(
            load_pcm16k(&missing),
            Err(AudioFileError::Open { .. })
        ));

        let text = dir.path().join("text.wav");
        std::fs::write(&text, b"this is not audio").unwrap();
        assert!(matches!(
            load_pcm16k(&text),
            Err(AudioFileError::NotWav { .. })
        ));

        let good = dir.path().join("good.wav");
        write_wav(
            &good,
            spec(16_000, 1, 16, false),
            16_000,
            tone(16_000, 440.0),
        );
        let bytes = std::fs::read(&good).unwrap();
        let cut = dir.path().join("cut.wav");
        std::fs::write(&cut, &bytes[..bytes.len() / 2 + 1]).unwrap();
        let result = load_pcm16k(&cut);
        assert!(
            matches!(result, Err(AudioFileError::Truncated { .. })),
            "{result:?}"
        );

        let header_only = dir.path().join("header.wav");
        std::fs::write(&header_only, &bytes[..30]).unwrap();
        assert!(load_pcm16k(&header_only).is_err());

        let empty = dir.path().join("empty.wav");
        write_wav(&empty, spec(16_000, 1, 16, false), 0, tone(16_000, 440.0));
        assert!(matches!(
            load_pcm16k(&empty),
            Err(AudioFileError::Empty { .. })
        ));
    }
}
