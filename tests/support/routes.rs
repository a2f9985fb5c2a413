//! Routes as the code registers them and as an OpenAPI document lists them.
#![allow(dead_code)]

use std::collections::BTreeSet;

use serde_json::Value;

/// The operation keys of an OpenAPI path item.
pub const METHODS: [&str; 8] = [
    "get", "put", "post", "delete", "options", "head", "patch", "trace",
];

/// `(path, method)` of every operation in the document.
pub fn documented(doc: &Value) -> BTreeSet<(String, String)> {
    let mut out = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for m in item.as_object().expect("path item").keys() {
            if METHODS.contains(&m.as_str()) {
                out.insert((path.clone(), m.clone()));
            }
        }
    }
    out
}

/// `(path, method)` of every `.route(..)` in `app()` in src/server/mod.rs, read from the
/// source so a route added without documentation shows up here.
pub fn registered() -> BTreeSet<(String, String)> {
    let src = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/src/server/mod.rs"))
        .expect("src/server/mod.rs");
    let body = src
        .split("pub fn app(")
        .nth(1)
        .and_then(|s| s.split(".fallback(").next())
        .expect("app() with a .fallback(..) in src/server/mod.rs");
    for other in [".nest(", ".merge(", ".route_service(", ".nest_service("] {
        assert!(
            !body.contains(other),
            "app() uses {other}: teach this parser about it"
        );
    }
    let mut out = BTreeSet::new();
    for (i, _) in body.match_indices(".route(") {
        // The call's text, up to its closing parenthesis.
        let rest = &body[i + ".route(".len()..];
        let mut depth = 1usize;
        let end = rest
            .char_indices()
            .find(|&(_, c)| {
                match c {
                    '(' => depth += 1,
                    ')' => depth -= 1,
                    _ => {}
                }
                depth == 0
            })
            .map(|(j, _)| j)
            .expect("unbalanced .route(");
        let call = &rest[..end];
        let path = call.split('"').nth(1).expect("route path literal");
        let mut found = 0;
        for m in METHODS {
            let token = format!("{m}(");
            for (j, _) in call.match_indices(&token) {
                let before = call[..j].chars().next_back();
                if before.is_none_or(|c| !(c.is_alphanumeric() || c == '_' || c == ':')) {
                    out.insert((path.to_string(), m.to_string()));
                    found += 1;
                }
            }
        }
        assert!(found > 0, "no method found in .route({call})");
    }
    out
}
