//! Language motions (corrections, resume state): a phrase that parses must
//! print as a phrase that parses back to the same motion.
#![no_main]

use libfuzzer_sys::fuzz_target;
use rth_server_fuzz::policy;

fuzz_target!(|data: &[u8]| {
    let Ok(phrase) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(motion) = policy().labeler.parse(phrase) {
        let printed = motion.to_string();
        let again = policy().labeler.parse(&printed).unwrap_or_else(|e| {
            panic!("{phrase:?} parsed, but its printed form {printed:?} does not: {e}")
        });
        assert_eq!(again, motion, "{phrase:?} printed as {printed:?}");
    }
});
