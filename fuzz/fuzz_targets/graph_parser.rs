//! Graph files: any text is parsed, checked against the built-in operators
//! and reported on, never panicked on.

#![no_main]

use std::sync::OnceLock;

use flow_engine::{GraphSpec, Registry, SourceFile, compile};
use libfuzzer_sys::fuzz_target;

fn registry() -> &'static Registry {
    static REGISTRY: OnceLock<Registry> = OnceLock::new();
    REGISTRY.get_or_init(flow_operators::builtin_registry)
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let file = SourceFile { path: "/nonexistent/fuzz.toml".into(), text: text.to_string() };
    match GraphSpec::parse(file) {
        Ok(spec) => match compile(spec, registry()) {
            // Rendering the diagnostics walks every span: they must lie within the text.
            Err(diagnostics) => drop(diagnostics.to_string()),
            Ok(plan) => drop(flow_engine::dot::to_dot(&plan)),
        },
        Err(diagnostics) => drop(diagnostics.to_string()),
    }
});
