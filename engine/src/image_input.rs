//! Image decoding and preprocessing (being written).
