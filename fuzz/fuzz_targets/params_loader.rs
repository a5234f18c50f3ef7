//! libFuzzer entry of [`relocd_fuzz::params_loader`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| relocd_fuzz::params_loader::run(data));
