//! Streaming a temporal model frame by frame. A [`StreamSpec`] splits a temporal model into
//! a per-frame model (image to features) and a head over feature sequences; a [`Stream`]
//! runs the backbone once per frame and keeps what the head needs between frames:
//!
//! - recurrent heads (`window: None`, sequence-to-sequence LSTMs): the head sees one step per
//!   frame and carries its state in the head session's state slots, so the output after
//!   frame t is step t of the whole-sequence run;
//! - window heads (`window: Some(w)`, sequence-to-one): the features of the last `w` frames
//!   are kept in a ring and the head runs over them, oldest first, so the output after frame
//!   t is the whole-sequence run over frames `max(0, t - w + 1)..=t`.
//!
//! Memory is fixed once the first frame has set the batch and frame size.

use crate::error::Error;
use crate::model::Model;
use crate::session::{Session, SessionOptions};
use crate::tensor::Tensor;
use std::sync::Arc;

/// How a temporal model streams.
#[derive(Clone, Debug)]
pub struct StreamSpec {
    /// Image `[N, 3, H, W]` to features `[N, features]`.
    pub frame: Arc<Model>,
    /// Features `[N, k, features]` to logits (`[N, classes]`, or `[N, 1, classes]` for a
    /// recurrent head).
    pub head: Arc<Model>,
    /// Frames the head sees (`None`: one step per frame, state in the head).
    pub window: Option<usize>,
    /// Feature width.
    pub features: usize,
    /// Output classes.
    pub classes: usize,
}

impl StreamSpec {
    /// Bytes a stream of `n` videos keeps between frames: the feature ring of a window head,
    /// or the head's state slots (LSTM h and c) of a recurrent one.
    pub fn state_bytes(&self, n: usize) -> Result<u64, Error> {
        match self.window {
            Some(w) => Ok((n * w * self.features * 4) as u64),
            None => {
                let shapes = [crate::shape::Shape::ntc(n, 1, self.features)];
                Ok(4 * crate::plan::Plan::build(self.head.graph(), &shapes, false)?.state_len() as u64)
            }
        }
    }
}

/// A stream on one video: push frames in order, read the prediction after each.
pub struct Stream {
    spec: Arc<StreamSpec>,
    frame: Session,
    head: Session,
    /// Batch and API frame shape fixed by the first frame after a reset.
    frame_shape: Vec<usize>,
    /// Features of the last `window` frames per sequence, `[n, window, features]`.
    ring: Vec<f32>,
    /// Frames since the last reset.
    count: u64,
    feat: Vec<f32>,
    seq: Vec<f32>,
    out: Vec<f32>,
    backbone_runs: u64,
}

impl std::fmt::Debug for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Stream").field("window", &self.spec.window).field("frames", &self.count).finish()
    }
}

impl Stream {
    /// A stream with its own sessions (`opts` for both) on `spec`.
    pub fn new(spec: Arc<StreamSpec>, opts: SessionOptions) -> Result<Stream, Error> {
        if spec.window == Some(0) {
            return Err(Error::InvalidConfig { key: "window".into(), reason: "must be at least 1".into() });
        }
        let frame = Session::new(Arc::clone(&spec.frame), opts)?;
        // One cached head plan per window length the first frames use.
        let cache = spec.window.map_or(0, |w| w + 1);
        let head = Session::new(Arc::clone(&spec.head), SessionOptions { plan_cache: cache, ..opts })?;
        Ok(Stream {
            spec,
            frame,
            head,
            frame_shape: Vec::new(),
            ring: Vec::new(),
            count: 0,
            feat: Vec::new(),
            seq: Vec::new(),
            out: Vec::new(),
            backbone_runs: 0,
        })
    }

    /// Frames pushed since the last reset.
    pub fn frames(&self) -> u64 {
        self.count
    }

    /// Times the backbone ran (once per accepted frame).
    pub fn backbone_runs(&self) -> u64 {
        self.backbone_runs
    }

    /// Starts a new video: forgets the frames and the head's state.
    pub fn reset(&mut self) {
        self.count = 0;
        self.frame_shape.clear();
        self.ring.fill(0.0);
        self.head.reset();
    }

    /// Pushes one frame (`[N, 3, H, W]`, the batch being N independent videos) and returns
    /// the prediction after it (`[N, classes]` logits). A frame whose shape differs from the
    /// first frame's since the last reset is an error and changes nothing.
    pub fn push(&mut self, frame: &Tensor) -> Result<Tensor, Error> {
        let shape = frame.shape();
        if !self.frame_shape.is_empty() && self.frame_shape != shape {
            return Err(Error::InputShape {
                expected: format!("{:?} (the stream's frame shape; reset() to change it)", self.frame_shape),
                found: shape.to_vec(),
                reason: "frame shape changed mid-stream".into(),
            });
        }
        if shape.len() != 4 {
            return Err(Error::InputShape {
                expected: "[N, 3, H, W] float32".into(),
                found: shape.to_vec(),
                reason: format!("rank {} (need 4)", shape.len()),
            });
        }
        let (n, f, classes) = (shape[0], self.spec.features, self.spec.classes);
        let nf = n.checked_mul(f).ok_or_else(|| Error::InputShape {
            expected: "a batch that fits in memory".into(),
            found: shape.to_vec(),
            reason: "batch too large".into(),
        })?;
        self.feat.resize(nf, 0.0);
        self.frame.run_into(shape, frame.data(), &mut self.feat)?;
        self.backbone_runs += 1;
        if self.frame_shape.is_empty() {
            self.frame_shape = shape.to_vec();
            self.ring = vec![0.0; self.spec.window.map_or(0, |w| nf * w)];
        }
        self.out.resize(n * classes, 0.0);
        let result = match self.spec.window {
            None => self.head.run_into(&[n, 1, f], &self.feat, &mut self.out),
            Some(w) => {
                let slot = (self.count % w as u64) as usize;
                for b in 0..n {
                    let dst = (b * w + slot) * f;
                    self.ring[dst..dst + f].copy_from_slice(&self.feat[b * f..(b + 1) * f]);
                }
                let k = (self.count + 1).min(w as u64) as usize;
                self.seq.resize(n * k * f, 0.0);
                for b in 0..n {
                    for j in 0..k {
                        // Oldest first: frame count - k + 1 + j.
                        let frame_no = self.count + 1 - k as u64 + j as u64;
                        let src = (b * w + (frame_no % w as u64) as usize) * f;
                        self.seq[(b * k + j) * f..(b * k + j + 1) * f]
                            .copy_from_slice(&self.ring[src..src + f]);
                    }
                }
                self.head.run_into(&[n, k, f], &self.seq[..n * k * f], &mut self.out)
            }
        };
        result?;
        self.count += 1;
        Tensor::new(vec![n, classes], self.out.clone())
    }
}
