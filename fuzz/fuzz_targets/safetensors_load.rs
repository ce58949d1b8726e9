//! Raw bytes → `WeightFile::from_bytes` (our caps, our header parser, our checks), then every
//! tensor read through its typed accessor. Accepted files must satisfy
//! `stairnet_fuzz::check_accepted_file` (invariants + agreement with the `safetensors` crate);
//! rejected files must give a one-line typed error.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stairnet::engine::weight_file::WeightFile;

fuzz_target!(|data: &[u8]| {
    match WeightFile::from_bytes(data) {
        Ok(wf) => stairnet_fuzz::check_accepted_file(data, &wf),
        Err(e) => {
            let msg = e.to_string();
            assert!(!msg.is_empty() && !msg.contains('\n'), "{msg:?}");
        }
    }
});
