//! A small JSON Schema checker for the subset utoipa emits (`$ref`, `type`, `oneOf`/`anyOf`/
//! `allOf`, `enum`, `required`, `properties`, `additionalProperties`, `items`, item counts and
//! numeric bounds), so the OpenAPI tests can hold real responses against the served document
//! without a full JSON Schema dependency.
#![allow(dead_code)]

use serde_json::Value;

/// Every `"$ref"` string anywhere in `v`, with the JSON pointer of the object holding it.
pub fn refs(v: &Value, at: &str, out: &mut Vec<(String, String)>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                if k == "$ref"
                    && let Some(r) = x.as_str()
                {
                    out.push((at.to_string(), r.to_string()));
                }
                let key = k.replace('~', "~0").replace('/', "~1");
                refs(x, &format!("{at}/{key}"), out);
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                refs(x, &format!("{at}/{i}"), out);
            }
        }
        _ => {}
    }
}

/// The `$ref`s of `doc` that are not local pointers resolving inside it.
pub fn dangling_refs(doc: &Value) -> Vec<String> {
    let mut all = Vec::new();
    refs(doc, "", &mut all);
    all.into_iter()
        .filter(|(_, r)| r.strip_prefix('#').and_then(|p| doc.pointer(p)).is_none())
        .map(|(at, r)| format!("{at}: {r}"))
        .collect()
}

/// Checks `value` against `schema` (resolving refs in `doc`). With `closed`, an object whose
/// schema lists `properties` but says nothing of `additionalProperties` may not carry other
/// keys: a response field missing from the document is an error. Returns every violation.
pub fn check(doc: &Value, schema: &Value, value: &Value, closed: bool) -> Vec<String> {
    let mut errors = Vec::new();
    walk(doc, schema, value, "$", closed, &mut errors, 0);
    errors
}

fn json_type_ok(t: &str, v: &Value) -> bool {
    match t {
        "null" => v.is_null(),
        "boolean" => v.is_boolean(),
        "string" => v.is_string(),
        "number" => v.is_number(),
        "integer" => v.is_i64() || v.is_u64() || v.as_f64().is_some_and(|f| f.fract() == 0.0),
        "array" => v.is_array(),
        "object" => v.is_object(),
        _ => false,
    }
}

fn walk(
    doc: &Value,
    schema: &Value,
    v: &Value,
    at: &str,
    closed: bool,
    errors: &mut Vec<String>,
    depth: usize,
) {
    if depth > 64 {
        errors.push(format!("{at}: schema nesting too deep (a ref loop?)"));
        return;
    }
    let d = depth + 1;
    if let Some(r) = schema.get("$ref").and_then(Value::as_str) {
        match r.strip_prefix('#').and_then(|p| doc.pointer(p)) {
            Some(target) => walk(doc, target, v, at, closed, errors, d),
            None => errors.push(format!("{at}: unresolved $ref {r}")),
        }
    }
    if let Some(alts) = schema.get("oneOf").and_then(Value::as_array) {
        let passing = alts
            .iter()
            .filter(|s| check_inner(doc, s, v, at, closed, d).is_empty())
            .count();
        if passing != 1 {
            errors.push(format!(
                "{at}: matches {passing} of the oneOf alternatives, not 1"
            ));
        }
    }
    if let Some(alts) = schema.get("anyOf").and_then(Value::as_array)
        && !alts
            .iter()
            .any(|s| check_inner(doc, s, v, at, closed, d).is_empty())
    {
        errors.push(format!("{at}: matches none of the anyOf alternatives"));
    }
    for s in schema
        .get("allOf")
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
    {
        walk(doc, s, v, at, closed, errors, d);
    }
    match schema.get("type") {
        Some(Value::String(t)) if !json_type_ok(t, v) => {
            errors.push(format!("{at}: {v} is not of type {t}"));
            return;
        }
        Some(Value::Array(ts))
            if !ts
                .iter()
                .filter_map(Value::as_str)
                .any(|t| json_type_ok(t, v)) =>
        {
            errors.push(format!("{at}: {v} is not of any type in {ts:?}"));
            return;
        }
        _ => {}
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array)
        && !e.contains(v)
    {
        errors.push(format!("{at}: {v} is not one of {e:?}"));
    }
    if let Some(x) = v.as_f64() {
        if let Some(min) = schema.get("minimum").and_then(Value::as_f64)
            && x < min
        {
            errors.push(format!("{at}: {x} < minimum {min}"));
        }
        if let Some(max) = schema.get("maximum").and_then(Value::as_f64)
            && x > max
        {
            errors.push(format!("{at}: {x} > maximum {max}"));
        }
    }
    if let Some(items) = v.as_array() {
        let n = items.len() as u64;
        if let Some(min) = schema.get("minItems").and_then(Value::as_u64)
            && n < min
        {
            errors.push(format!("{at}: {n} items < minItems {min}"));
        }
        if let Some(max) = schema.get("maxItems").and_then(Value::as_u64)
            && n > max
        {
            errors.push(format!("{at}: {n} items > maxItems {max}"));
        }
        if let Some(item) = schema.get("items") {
            for (i, x) in items.iter().enumerate() {
                walk(doc, item, x, &format!("{at}[{i}]"), closed, errors, d);
            }
        }
    }
    if let Some(obj) = v.as_object() {
        for r in schema
            .get("required")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
            .filter_map(Value::as_str)
        {
            if !obj.contains_key(r) {
                errors.push(format!("{at}: required property `{r}` is missing"));
            }
        }
        let props = schema.get("properties").and_then(Value::as_object);
        for (k, x) in obj {
            let here = format!("{at}.{k}");
            match (
                props.and_then(|p| p.get(k)),
                schema.get("additionalProperties"),
            ) {
                (Some(s), _) => walk(doc, s, x, &here, closed, errors, d),
                (None, Some(Value::Bool(false))) => {
                    errors.push(format!("{here}: not allowed (additionalProperties: false)"))
                }
                (None, Some(s @ Value::Object(_))) => walk(doc, s, x, &here, closed, errors, d),
                (None, None) if closed && props.is_some() => {
                    errors.push(format!("{here}: not in the schema's properties"))
                }
                _ => {}
            }
        }
    }
}

fn check_inner(
    doc: &Value,
    schema: &Value,
    v: &Value,
    at: &str,
    closed: bool,
    depth: usize,
) -> Vec<String> {
    let mut e = Vec::new();
    walk(doc, schema, v, at, closed, &mut e, depth);
    e
}
