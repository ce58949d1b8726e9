//! Strict safetensors reading and atomic writing (being written).
