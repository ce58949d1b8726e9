//! Calibration: activation ranges of the float model over representative inputs
//! (QUANTIZATION.md §7).

use crate::error::Error;
use crate::graph::{Graph, Op};
use crate::model::Model;
use crate::session::SessionOptions;
use crate::tensor::Tensor;
use std::sync::Arc;

/// How a value's range is chosen from what calibration saw.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Method {
    /// Minimum and maximum over every sample (TFLite's converter; the default).
    MinMax,
    /// Clip to the given two-sided percentile of all values (e.g. 99.99), from a histogram.
    Percentile(f64),
}

impl Method {
    /// The name recorded in metadata (`minmax`, `percentile:99.99`).
    pub fn name(&self) -> String {
        match self {
            Method::MinMax => "minmax".into(),
            Method::Percentile(p) => format!("percentile:{p}"),
        }
    }

    /// Parses [`Method::name`] (`percentile` alone means 99.99).
    pub fn from_name(s: &str) -> Option<Method> {
        match s {
            "minmax" => Some(Method::MinMax),
            "percentile" => Some(Method::Percentile(99.99)),
            _ => {
                let p: f64 = s.strip_prefix("percentile:")?.parse().ok()?;
                (p > 50.0 && p <= 100.0).then_some(Method::Percentile(p))
            }
        }
    }
}

/// Calibrated ranges `(min, max)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Ranges {
    /// The graph input.
    pub input: (f32, f32),
    /// Each graph node's output, by node index.
    pub nodes: Vec<(f32, f32)>,
    /// For convolutions with a residual input: the convolution's own output before the add.
    pub conv_out: Vec<Option<(f32, f32)>>,
    /// Samples seen.
    pub samples: usize,
}

/// Bins of the percentile histograms.
const BINS: usize = 4096;

/// One tracked value: running range and, in the second pass, a histogram over it.
#[derive(Clone)]
struct Track {
    lo: f32,
    hi: f32,
    hist: Vec<u64>,
}

impl Track {
    fn new() -> Track {
        Track { lo: f32::INFINITY, hi: f32::NEG_INFINITY, hist: Vec::new() }
    }

    fn see(&mut self, v: &[f32]) {
        for &x in v {
            if x.is_finite() {
                self.lo = self.lo.min(x);
                self.hi = self.hi.max(x);
            }
        }
    }

    fn bin(&self, x: f32) -> usize {
        let span = (self.hi - self.lo).max(f32::MIN_POSITIVE);
        (((x - self.lo) / span * BINS as f32) as usize).min(BINS - 1)
    }

    fn count(&mut self, v: &[f32]) {
        if self.hist.is_empty() {
            self.hist = vec![0; BINS];
        }
        for &x in v {
            if x.is_finite() {
                let b = self.bin(x);
                self.hist[b] += 1;
            }
        }
    }

    fn range(&self, method: Method) -> (f32, f32) {
        if !self.lo.is_finite() {
            return (0.0, 0.0);
        }
        match method {
            Method::MinMax => (self.lo, self.hi),
            Method::Percentile(p) => {
                let total: u64 = self.hist.iter().sum();
                if total == 0 {
                    return (self.lo, self.hi);
                }
                let tail = ((1.0 - p / 100.0) * total as f64).floor() as u64;
                let width = (self.hi - self.lo) / BINS as f32;
                let (mut acc, mut lo_bin) = (0u64, 0usize);
                for (i, &c) in self.hist.iter().enumerate() {
                    if acc + c > tail {
                        lo_bin = i;
                        break;
                    }
                    acc += c;
                }
                let (mut acc, mut hi_bin) = (0u64, BINS - 1);
                for (i, &c) in self.hist.iter().enumerate().rev() {
                    if acc + c > tail {
                        hi_bin = i;
                        break;
                    }
                    acc += c;
                }
                let lo = (self.lo + lo_bin as f32 * width).max(self.lo);
                let hi = (self.lo + (hi_bin + 1) as f32 * width).min(self.hi);
                (lo, hi)
            }
        }
    }
}

/// Runs the float `model` over every NCHW batch of `inputs` and returns the ranges of every
/// value, the way `method` picks them. `inputs` is called once per pass (twice for a
/// percentile) and yields the batches in order.
///
/// # Errors
/// Any error of the runs (shapes, non-finite values), or no input at all.
pub fn calibrate<I>(
    model: &Arc<Model>,
    inputs: impl Fn() -> I,
    method: Method,
    threads: usize,
) -> Result<Ranges, Error>
where
    I: Iterator<Item = Result<Tensor, Error>>,
{
    let graph: &Graph = model.graph();
    let names: Vec<&str> = graph.nodes.iter().map(|n| n.name.as_str()).collect();
    let residual_of: Vec<Option<usize>> = graph
        .nodes
        .iter()
        .map(|n| match (&n.op, n.inputs.get(1)) {
            (Op::Conv(_), Some(v)) => Some(v.0),
            _ => None,
        })
        .collect();
    // Track index: 0 = input, 1 + i = node i, 1 + nodes + i = pre-add of node i.
    let nn = graph.nodes.len();
    let mut tracks = vec![Track::new(); 1 + 2 * nn];
    let mut session = model.session(SessionOptions { threads, ..SessionOptions::default() })?;
    let passes = if matches!(method, Method::Percentile(_)) { 2 } else { 1 };
    let mut samples = 0;
    for pass in 0..passes {
        for batch in inputs() {
            let x = batch?;
            let (_, taps) = session.run_capture(&x, &names)?;
            if pass == 0 {
                samples += x.shape()[0];
            }
            let observe = |t: &mut Track, v: &[f32]| if pass == 0 { t.see(v) } else { t.count(v) };
            observe(&mut tracks[0], x.data());
            for (i, t) in taps.iter().enumerate() {
                observe(&mut tracks[1 + i], t.data());
                if let Some(r) = residual_of[i] {
                    let res = if r == Graph::INPUT.0 {
                        x.data()
                    } else {
                        let j = graph.nodes.iter().position(|n| n.output.0 == r).unwrap_or(0);
                        taps[j].data()
                    };
                    let pre: Vec<f32> = t.data().iter().zip(res).map(|(o, r)| o - r).collect();
                    observe(&mut tracks[1 + nn + i], &pre);
                }
            }
        }
    }
    if samples == 0 {
        return Err(Error::InvalidConfig {
            key: "calibration".into(),
            reason: "no calibration inputs".into(),
        });
    }
    Ok(Ranges {
        input: tracks[0].range(method),
        nodes: (0..nn).map(|i| tracks[1 + i].range(method)).collect(),
        conv_out: (0..nn).map(|i| residual_of[i].map(|_| tracks[1 + nn + i].range(method))).collect(),
        samples,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_clips_a_long_tail() {
        let mut t = Track::new();
        let mut v: Vec<f32> = (0..100_000).map(|i| (i % 1000) as f32 / 1000.0).collect();
        v.push(1000.0);
        t.see(&v);
        t.count(&v);
        assert_eq!(t.range(Method::MinMax), (0.0, 1000.0));
        let (lo, hi) = t.range(Method::Percentile(99.9));
        assert!(lo <= 0.01 && hi < 2.0, "{lo} {hi}");
    }

    #[test]
    fn method_names_round_trip() {
        for m in [Method::MinMax, Method::Percentile(99.99), Method::Percentile(99.9)] {
            assert_eq!(Method::from_name(&m.name()), Some(m));
        }
        assert_eq!(Method::from_name("percentile:40"), None);
    }
}
