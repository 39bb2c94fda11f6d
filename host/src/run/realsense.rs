//! The live Intel RealSense (D455) point-cloud source, behind the `realsense` cargo feature
//! (`realsense-rust`, which links librealsense2 through pkg-config). Without the feature,
//! [`start`] refuses with [`RealSenseError::NotBuilt`], which the configuration reports as one
//! line. CI compile-checks the source with the bindings' docs-only mode, which links nothing:
//! `cargo check -p avp-host --features realsense-docs-only`.
//!
//! Each depth frame (Z16 × the sensor's depth units) is deprojected with the stream's own
//! intrinsics, moved to the base frame with `point_cloud.extrinsics`, cropped and sampled
//! ([`crate::point_cloud::Preprocessor`]); it is stamped with its host arrival time.

use std::sync::atomic::AtomicBool;
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::thread::JoinHandle;

use super::config::RealSenseSource;
use super::sources::{CloudPipeline, SourceEvent};

/// What an avp built without the feature says for `source = "realsense"`.
pub const NOT_BUILT: &str = "\"realsense\" needs avp built with `--features realsense` (and librealsense2 installed); use \"replay\" or \"sim\", or rebuild";

/// Why the camera could not start.
#[derive(Debug, thiserror::Error)]
pub enum RealSenseError {
    /// This binary was built without the `realsense` feature.
    #[error("{NOT_BUILT}")]
    NotBuilt,
    /// librealsense2 refused (no device, a stream it cannot deliver, …).
    #[error("{0}")]
    Device(String),
}

/// Starts the camera thread, delivering preprocessed clouds to `tx` until `stop`.
#[cfg(not(feature = "realsense"))]
pub fn start(
    _source: &RealSenseSource,
    _pipeline: CloudPipeline,
    _tx: Sender<SourceEvent>,
    _stop: Arc<AtomicBool>,
) -> Result<JoinHandle<()>, RealSenseError> {
    Err(RealSenseError::NotBuilt)
}

/// Starts the camera thread, delivering preprocessed clouds to `tx` until `stop`.
#[cfg(feature = "realsense")]
pub fn start(
    source: &RealSenseSource,
    pipeline: CloudPipeline,
    tx: Sender<SourceEvent>,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<()>, RealSenseError> {
    live::start(source.clone(), pipeline, tx, stop)
}

#[cfg(feature = "realsense")]
mod live {
    use std::collections::HashSet;
    use std::ffi::CString;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::mpsc::{self, Sender};
    use std::sync::Arc;
    use std::thread::JoinHandle;
    use std::time::Duration;

    use realsense_rust::config::Config;
    use realsense_rust::context::Context;
    use realsense_rust::frame::{DepthFrame, FrameEx, PixelKind};
    use realsense_rust::kind::{Rs2Format, Rs2StreamKind};
    use realsense_rust::pipeline::{ActivePipeline, InactivePipeline};

    use super::{RealSenseError, RealSenseSource};
    use crate::motion::Seconds;
    use crate::point_cloud::{Intrinsics, Preprocessor};
    use crate::run::observation::{Sample, TimedCloud};
    use crate::run::sources::{CloudPipeline, SourceEvent};

    fn dev(e: impl std::fmt::Display) -> RealSenseError {
        RealSenseError::Device(e.to_string())
    }

    fn open(source: &RealSenseSource) -> Result<ActivePipeline, RealSenseError> {
        let context = Context::new().map_err(dev)?;
        if context.query_devices(HashSet::new()).is_empty() {
            return Err(RealSenseError::Device(
                "no RealSense camera attached".into(),
            ));
        }
        let pipeline = InactivePipeline::try_from(&context).map_err(dev)?;
        let mut config = Config::new();
        if !source.serial.is_empty() {
            let serial = CString::new(source.serial.as_str()).map_err(dev)?;
            config.enable_device_from_serial(&serial).map_err(dev)?;
        }
        config
            .enable_stream(
                Rs2StreamKind::Depth,
                None,
                source.width as usize,
                source.height as usize,
                Rs2Format::Z16,
                source.fps as usize,
            )
            .map_err(dev)?;
        pipeline.start(Some(config)).map_err(dev)
    }

    pub(super) fn start(
        source: RealSenseSource,
        pipeline: CloudPipeline,
        tx: Sender<SourceEvent>,
        stop: Arc<AtomicBool>,
    ) -> Result<JoinHandle<()>, RealSenseError> {
        let (ready_tx, ready_rx) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("realsense".into())
            .spawn(move || {
                let mut active = match open(&source) {
                    Ok(a) => {
                        let _ = ready_tx.send(Ok(()));
                        a
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                while !stop.load(Ordering::Relaxed) {
                    let frames = match active.wait(Some(Duration::from_millis(500))) {
                        Ok(f) => f,
                        Err(e) => {
                            tracing::warn!("RealSense: {e}");
                            continue;
                        }
                    };
                    let t = Seconds::now();
                    for depth in frames.frames_of_type::<DepthFrame>() {
                        match cloud(&depth, &pipeline) {
                            Ok(points) => {
                                let sample = Sample::Cloud(TimedCloud { t, points });
                                if tx.send(SourceEvent::Sample(sample)).is_err() {
                                    return;
                                }
                            }
                            Err(e) => tracing::warn!("RealSense frame dropped: {e}"),
                        }
                    }
                }
            })
            .map_err(dev)?;
        ready_rx
            .recv()
            .map_err(|_| RealSenseError::Device("camera thread died".into()))??;
        Ok(thread)
    }

    fn cloud(
        depth: &DepthFrame,
        pipeline: &CloudPipeline,
    ) -> Result<Vec<[f32; 3]>, RealSenseError> {
        let units = depth.depth_units().map_err(dev)?;
        let intr = depth.stream_profile().intrinsics().map_err(dev)?;
        let (w, h) = (depth.width(), depth.height());
        let mut metres = Vec::with_capacity(w * h);
        for row in 0..h {
            for col in 0..w {
                metres.push(match depth.get_unchecked(col, row) {
                    PixelKind::Z16 { depth } => f32::from(*depth) * units,
                    _ => 0.0,
                });
            }
        }
        let pre = Preprocessor {
            intrinsics: Intrinsics {
                width: w as u32,
                height: h as u32,
                fx: intr.fx(),
                fy: intr.fy(),
                cx: intr.ppx(),
                cy: intr.ppy(),
            },
            cam_to_base: pipeline
                .to_base
                .unwrap_or_else(nalgebra::Isometry3::identity),
            workspace: pipeline.crop,
            n_points: pipeline.n_points,
        };
        pre.process(&metres).map_err(dev)
    }
}
