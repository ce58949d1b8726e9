pub use stairnet_engine as engine;
pub use stairnet_models as models;
pub use stairnet_ops as ops;
