//! libFuzzer entry of [`relocd_fuzz::ros2_messages`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| relocd_fuzz::ros2_messages::run(data));
