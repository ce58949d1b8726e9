//! StairNet inference: MobileNetV2/V1 and MobileViT stair-recognition models, loaded from
//! PyTorch `state_dict` safetensors files and run on the CPU with SIMD kernels.
//!
//! This crate re-exports the three library crates: [`ops`] (kernels), [`engine`] (weight
//! files, tensors, models, sessions, errors, image input) and [`models`] (the architectures).
//!
//! # A first run
//!
//! Load a weight file, open a session, run a batch of NCHW `f32` images, read the logits:
//!
//! ```
//! use std::path::Path;
//! use std::sync::Arc;
//! use stairnet::engine::{SessionOptions, Tensor};
//! use stairnet::models::{self, BuildOptions};
//!
//! # fn main() -> Result<(), stairnet::engine::Error> {
//! // `None`: the architecture comes from the file's `arch` metadata (or pass
//! // `Some("mobilenetv2_100")`); widths and the class count come from the weight shapes.
//! let path = Path::new("tests/fixtures/mnv2_timm_w100_224_f16/weights.safetensors");
//! let model = Arc::new(models::load(None, path, &BuildOptions::default())?);
//! let mut session = model.session(SessionOptions::default())?;
//!
//! // One 224 x 224 RGB image, NCHW, already normalised (ImageNet mean and std for the
//! // MobileNets: `model.info().normalization`).
//! let (h, w) = model.info().default_input;
//! let x = Tensor::new(vec![1, 3, h, w], vec![0.0; 3 * h * w])?;
//! let logits = session.run(&x)?;
//! assert_eq!(logits.shape(), [1, model.num_classes()]);
//! let best = (0..model.num_classes()).max_by(|&a, &b| logits.data()[a].total_cmp(&logits.data()[b]));
//! println!("{}", model.info().classes[best.unwrap_or(0)]);
//! # Ok(())
//! # }
//! ```
//!
//! With the default `image` feature, [`engine::image_input`] turns a PNG, JPEG, BMP or PNM
//! file into that input (`read_image`, then `preprocess` with the model's normalisation);
//! without it (`default-features = false`) the crate has no image decoders. Every failure is
//! a typed [`engine::Error`] whose `Display` is one line.
//!
//! # Features
//!
//! * `image` (default): the image decoders of [`engine::image_input`].
//! * `cli` (default): the `stairnet` command-line binary (`cargo install --path .`). A
//!   library user turns both off with `default-features = false` (and adds
//!   `features = ["image"]` to keep the decoders).

pub use stairnet_engine as engine;
pub use stairnet_models as models;
pub use stairnet_ops as ops;
