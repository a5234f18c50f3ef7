//! libFuzzer entry of [`relocd_fuzz::mission_loader`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| relocd_fuzz::mission_loader::run(data));
