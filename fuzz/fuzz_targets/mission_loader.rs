//! The mission loader: any text is an error or a mission that passed validation.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relocd::sitl::mission::Mission;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let file = std::path::Path::new("fuzz.yaml");
    if let Ok(m) = Mission::parse(text, file) {
        assert!(
            m.validate(file).is_ok(),
            "a parsed mission fails its own validation"
        );
    }
});
