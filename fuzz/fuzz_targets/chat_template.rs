//! Chat templates from any bytes: compiling and rendering a driving prompt ends with a string or
//! an error (fuel stops loops without end), never a panic or a hang.
#![no_main]

use libfuzzer_sys::fuzz_target;
use maxv1_model::chat::{ChatTemplate, Message};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(t) = ChatTemplate::compile(text.to_string(), "fuzz input".into()) {
        let _ = t.render(&[Message::user_with_image("You are driving. Predict 10 waypoints.")], true);
    }
});
