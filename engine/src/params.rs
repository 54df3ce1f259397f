//! Operator parameters: their declared types, defaults and docs, and the
//! checks that point at the offending value in the graph file.
//!
//! Built-in operators declare parameters as a typed config struct; its JSON
//! schema (from `schemars`, doc comments included) becomes a list of
//! [`ParamSpec`]s, so `flow list` and `flow check` read the same source as the
//! code does. Plugins declare the same `ParamSpec`s through their ABI.

use std::fmt;

use serde::Serialize;
use serde_json::Value as Json;
use toml::Spanned;

use crate::diagnostic::{Diagnostic, suggestion};

/// The type of a parameter's value.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ParamType {
    /// `true` or `false`.
    Bool,
    /// A whole number.
    Integer,
    /// Any number.
    Number,
    /// A string.
    String,
    /// One of a fixed set of strings.
    Choice(Vec<String>),
    /// An array.
    Array,
    /// A table.
    Table,
}

impl fmt::Display for ParamType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ParamType::Bool => f.write_str("bool"),
            ParamType::Integer => f.write_str("integer"),
            ParamType::Number => f.write_str("number"),
            ParamType::String => f.write_str("string"),
            ParamType::Choice(options) => write!(f, "one of {}", options.join("|")),
            ParamType::Array => f.write_str("array"),
            ParamType::Table => f.write_str("table"),
        }
    }
}

/// One declared parameter of an operator.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ParamSpec {
    /// The key in the node table.
    pub name: String,
    /// The value's type.
    #[serde(rename = "type")]
    pub ty: ParamType,
    /// Whether the graph must give it (it has no default).
    pub required: bool,
    /// The default, as TOML-like text, where there is one.
    pub default: Option<String>,
    /// What it does.
    pub doc: String,
    /// Smallest allowed value, for numbers.
    pub minimum: Option<f64>,
    /// Largest allowed value, for numbers.
    pub maximum: Option<f64>,
    /// The range of the Rust integer type behind an integer parameter
    /// (`u32`: 0 to 4294967295), checked like `minimum` and `maximum`.
    #[serde(skip)]
    pub integer_range: Option<(f64, f64)>,
}

impl ParamSpec {
    /// A parameter of type `ty` with no default, range or doc, for plugins and tests.
    pub fn new(name: impl Into<String>, ty: ParamType) -> Self {
        Self {
            name: name.into(),
            ty,
            required: false,
            default: None,
            doc: String::new(),
            minimum: None,
            maximum: None,
            integer_range: None,
        }
    }
}

/// The JSON schema of `T` (draft 2020-12, subschemas inline), as configs
/// and message types are described.
pub fn schema_of<T: schemars::JsonSchema>() -> schemars::Schema {
    schemars::generate::SchemaSettings::draft2020_12()
        .with(|s| s.inline_subschemas = true)
        .into_generator()
        .into_root_schema_for::<T>()
}

/// Reads the parameter list and the top-level doc out of a config's JSON schema.
pub fn from_schema(schema: &Json) -> (String, Vec<ParamSpec>) {
    let doc = schema.get("description").and_then(Json::as_str).unwrap_or_default().to_string();
    let required: Vec<&str> =
        schema.get("required").and_then(Json::as_array).into_iter().flatten().filter_map(Json::as_str).collect();
    let params = schema
        .get("properties")
        .and_then(Json::as_object)
        .into_iter()
        .flatten()
        .map(|(name, prop)| ParamSpec {
            name: name.clone(),
            ty: param_type(prop),
            required: required.contains(&name.as_str()),
            default: prop.get("default").filter(|d| !d.is_null()).map(Json::to_string),
            doc: prop.get("description").and_then(Json::as_str).unwrap_or_default().to_string(),
            minimum: prop.get("minimum").and_then(Json::as_f64),
            maximum: prop.get("maximum").and_then(Json::as_f64),
            integer_range: format_of(prop).and_then(integer_range),
        })
        .collect();
    (doc, params)
}

/// The schema's `format` of a property, looking through `Option`.
fn format_of(prop: &Json) -> Option<&str> {
    if let Some(format) = prop.get("format").and_then(Json::as_str) {
        return Some(format);
    }
    prop.get("anyOf")?.as_array()?.iter().find_map(|variant| variant.get("format").and_then(Json::as_str))
}

/// The range of the integer type schemars names by `format`.
fn integer_range(format: &str) -> Option<(f64, f64)> {
    Some(match format {
        "uint8" => (0.0, u8::MAX as f64),
        "uint16" => (0.0, u16::MAX as f64),
        "uint32" => (0.0, u32::MAX as f64),
        "uint64" | "uint" | "uint128" => (0.0, f64::INFINITY),
        "int8" => (i8::MIN as f64, i8::MAX as f64),
        "int16" => (i16::MIN as f64, i16::MAX as f64),
        "int32" => (i32::MIN as f64, i32::MAX as f64),
        _ => return None,
    })
}

fn param_type(prop: &Json) -> ParamType {
    // `Option<T>` of a structured T shows as anyOf [T, null]: the type is T's.
    if let Some(variants) = prop.get("anyOf").and_then(Json::as_array)
        && let Some(inner) = variants.iter().find(|v| v.get("type").and_then(Json::as_str) != Some("null"))
    {
        return param_type(inner);
    }
    let choices = |list: &Vec<Json>| list.iter().filter_map(Json::as_str).map(String::from).collect::<Vec<_>>();
    if let Some(list) = prop.get("enum").and_then(Json::as_array) {
        return ParamType::Choice(choices(list));
    }
    if let Some(variants) = prop.get("oneOf").and_then(Json::as_array) {
        let consts: Vec<Json> = variants.iter().filter_map(|v| v.get("const").cloned()).collect();
        if consts.len() == variants.len() {
            return ParamType::Choice(choices(&consts));
        }
    }
    // `Option<T>` shows as ["T", "null"]: the parameter's type is T.
    let ty = match prop.get("type") {
        Some(Json::Array(types)) => types.iter().filter_map(Json::as_str).find(|t| *t != "null").unwrap_or("string"),
        Some(Json::String(t)) => t.as_str(),
        _ => "table",
    };
    match ty {
        "boolean" => ParamType::Bool,
        "integer" => ParamType::Integer,
        "number" => ParamType::Number,
        "string" => ParamType::String,
        "array" => ParamType::Array,
        _ => ParamType::Table,
    }
}

/// Checks the parameters given to a node against the operator's declaration:
/// unknown keys (with the nearest valid one), missing required ones, types
/// and ranges. `node_span` is where to point when a parameter is missing.
pub fn check_params(
    specs: &[ParamSpec],
    given: &[(Spanned<String>, Spanned<toml::Value>)],
    op: &str,
    node_span: std::ops::Range<usize>,
) -> Vec<Diagnostic> {
    let mut errors = Vec::new();
    let names = || specs.iter().map(|s| s.name.as_str());
    for (key, value) in given {
        match specs.iter().find(|s| &s.name == key.get_ref()) {
            Some(spec) => errors.extend(check_value(spec, value)),
            None => errors.push(
                Diagnostic::at(key.span(), format!("unknown parameter `{}` for operator `{op}`", key.get_ref()))
                    .label("not a parameter of this operator")
                    .help(format!("{} (`flow inspect {op}` lists its parameters)", suggestion(key.get_ref(), names()))),
            ),
        }
    }
    for spec in specs.iter().filter(|s| s.required) {
        if !given.iter().any(|(k, _)| k.get_ref() == &spec.name) {
            errors.push(
                Diagnostic::at(node_span.clone(), format!("missing parameter `{}` for operator `{op}`", spec.name))
                    .label("in this node")
                    .help(format!("add `{} = ...` ({}): {}", spec.name, spec.ty, spec.doc)),
            );
        }
    }
    errors
}

fn check_value(spec: &ParamSpec, value: &Spanned<toml::Value>) -> Option<Diagnostic> {
    let v = value.get_ref();
    if let Some(bad) = non_finite(v) {
        return Some(
            Diagnostic::at(value.span(), format!("`{}` cannot be {bad}", spec.name))
                .label("not a finite number")
                .help(format!("parameters take finite numbers; {}: {}", spec.name, spec.doc)),
        );
    }
    let number = as_number(v);
    if let (ParamType::Choice(options), false) = (&spec.ty, fits_type(spec, v)) {
        let text = v.as_str().unwrap_or_default();
        return Some(
            Diagnostic::at(value.span(), format!("`{}` cannot be {}", spec.name, v_text(v)))
                .label(format!("expected {}", spec.ty))
                .help(suggestion(text, options.iter().map(String::as_str))),
        );
    }
    if !fits_type(spec, v) {
        return Some(
            Diagnostic::at(
                value.span(),
                format!("`{}` must be {}, found {}", spec.name, article(&spec.ty), v.type_str()),
            )
            .label(format!("expected {}", spec.ty))
            .help(format!("{}: {}", spec.name, spec.doc)),
        );
    }
    let n = number?;
    if let Some((lo, hi)) = spec.integer_range.filter(|(lo, hi)| n < *lo || n > *hi) {
        let range = if hi.is_finite() { format!("between {lo} and {hi}") } else { format!("at least {lo}") };
        return Some(
            Diagnostic::at(value.span(), format!("`{}` is out of range", spec.name))
                .label(format!("must be {range}"))
                .help(format!("{}: {}", spec.name, spec.doc)),
        );
    }
    let below = spec.minimum.is_some_and(|min| n < min);
    let above = spec.maximum.is_some_and(|max| n > max);
    (below || above).then(|| {
        let range = match (spec.minimum, spec.maximum) {
            (Some(lo), Some(hi)) => format!("between {lo} and {hi}"),
            (Some(lo), None) => format!("at least {lo}"),
            (None, Some(hi)) => format!("at most {hi}"),
            (None, None) => unreachable!("a bound was crossed"),
        };
        Diagnostic::at(value.span(), format!("`{}` is out of range", spec.name))
            .label(format!("must be {range}"))
            .help(format!("{}: {}", spec.name, spec.doc))
    })
}

fn as_number(v: &toml::Value) -> Option<f64> {
    v.as_integer().map(|n| n as f64).or_else(|| v.as_float())
}

/// Whether `v` has the parameter's type (and, for a choice, is one of its options).
fn fits_type(spec: &ParamSpec, v: &toml::Value) -> bool {
    match &spec.ty {
        ParamType::Bool => v.is_bool(),
        ParamType::Integer => v.is_integer(),
        ParamType::Number => as_number(v).is_some(),
        ParamType::String => v.is_str(),
        ParamType::Choice(options) => v.as_str().is_some_and(|text| options.iter().any(|o| o == text)),
        ParamType::Array => v.is_array(),
        ParamType::Table => v.is_table(),
    }
}

/// Whether the given parameters would deserialize into the operator's
/// config: every key known, every required one given, every value of its
/// type (an integer within its Rust type). Values may still be out of their
/// declared range: the operator's own checks can then run on them too.
pub fn well_typed(specs: &[ParamSpec], given: &[(Spanned<String>, Spanned<toml::Value>)]) -> bool {
    let fits = |(key, value): &(Spanned<String>, Spanned<toml::Value>)| {
        specs.iter().find(|s| &s.name == key.get_ref()).is_some_and(|spec| {
            let v = value.get_ref();
            let in_type = spec.integer_range.is_none_or(|(lo, hi)| as_number(v).is_none_or(|n| n >= lo && n <= hi));
            fits_type(spec, v) && in_type
        })
    };
    given.iter().all(fits)
        && specs.iter().filter(|s| s.required).all(|s| given.iter().any(|(k, _)| k.get_ref() == &s.name))
}

/// The first NaN or infinity in a value, arrays and tables included.
fn non_finite(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Float(f) if !f.is_finite() => Some(*f),
        toml::Value::Array(items) => items.iter().find_map(non_finite),
        toml::Value::Table(table) => table.values().find_map(non_finite),
        _ => None,
    }
}

fn v_text(v: &toml::Value) -> String {
    match v.as_str() {
        Some(s) => format!("\"{s}\""),
        None => format!("a {}", v.type_str()),
    }
}

fn article(ty: &ParamType) -> String {
    match ty {
        ParamType::Integer | ParamType::Array => format!("an {ty}"),
        _ => format!("a {ty}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use schemars::JsonSchema;

    /// A test config.
    #[allow(dead_code)]
    #[derive(JsonSchema, serde::Deserialize, serde::Serialize, Default)]
    #[serde(default, deny_unknown_fields)]
    struct Example {
        /// How many.
        #[schemars(range(min = 1, max = 10))]
        count: u32,
        /// Which way.
        mode: Mode,
        /// Maybe a path.
        path: Option<String>,
    }

    #[allow(dead_code)]
    #[derive(JsonSchema, serde::Deserialize, serde::Serialize, Default)]
    #[serde(rename_all = "kebab-case")]
    enum Mode {
        /// Fast.
        #[default]
        Fast,
        /// Slow.
        Slow,
    }

    fn specs() -> Vec<ParamSpec> {
        from_schema(schema_of::<Example>().as_value()).1
    }

    #[test]
    fn schema_gives_types_defaults_docs_and_ranges() {
        let specs = specs();
        let count = specs.iter().find(|s| s.name == "count").unwrap();
        assert_eq!((count.ty.clone(), count.minimum, count.maximum), (ParamType::Integer, Some(1.0), Some(10.0)));
        assert_eq!(count.doc, "How many.");
        assert!(!count.required);
        let mode = specs.iter().find(|s| s.name == "mode").unwrap();
        assert_eq!(mode.ty, ParamType::Choice(vec!["fast".into(), "slow".into()]));
        assert_eq!(mode.default.as_deref(), Some("\"fast\""));
        assert_eq!(specs.iter().find(|s| s.name == "path").unwrap().ty, ParamType::String);
    }

    #[test]
    fn checks_name_type_range_and_choice() {
        let text = "cuont = 1\ncount = 11\nmode = \"slwo\"\npath = 3\n";
        let table = toml::de::DeTable::parse(text).unwrap().into_inner();
        let given: Vec<_> = table
            .into_iter()
            .map(|(k, v)| {
                (
                    Spanned::new(k.span(), k.get_ref().to_string()),
                    Spanned::new(v.span(), crate::spec::to_toml_value(v.get_ref()).unwrap()),
                )
            })
            .collect();
        let errors = check_params(&specs(), &given, "ex", 0..1);
        let messages: Vec<_> = errors.iter().map(|d| d.message.as_str()).collect();
        assert_eq!(
            messages,
            [
                "unknown parameter `cuont` for operator `ex`",
                "`count` is out of range",
                "`mode` cannot be \"slwo\"",
                "`path` must be a string, found integer"
            ]
        );
        assert!(errors[0].help.as_deref().unwrap().contains("did you mean `count`?"));
    }
}
