//! The parameters loader (also the overrides loader): any text is an error or parameters, and
//! a loaded set holds only in-range values.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relocd::params::{PARAMS, Params, entries_from_yaml_str};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(entries) = entries_from_yaml_str(text, "fuzz") {
        let mut p = Params::default();
        if p.apply(&entries, "fuzz").is_ok() {
            for info in PARAMS {
                let v = p.get(info.path).expect("every parameter has a value");
                assert!(
                    info.kind.accept(&v).is_ok(),
                    "{} = {v} accepted out of range",
                    info.path
                );
            }
        }
    }
});
