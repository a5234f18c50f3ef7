//! libFuzzer entry of [`relocd_fuzz::fleet_records`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| relocd_fuzz::fleet_records::run(data));
