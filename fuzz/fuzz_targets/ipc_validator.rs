//! libFuzzer entry of [`relocd_fuzz::ipc_validator`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| relocd_fuzz::ipc_validator::run(data));
