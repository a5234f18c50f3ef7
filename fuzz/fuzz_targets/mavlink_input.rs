//! libFuzzer entry of [`relocd_fuzz::mavlink_input`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| relocd_fuzz::mavlink_input::run(data));
