//! Hostile numbers for every numeric parameter of every operator, generated
//! from the parameter specs, so a new operator is covered without a new
//! test: NaN and infinities are refused at their key, and extreme values are
//! refused or accepted, but never make a check or a build panic.

use std::panic::{AssertUnwindSafe, catch_unwind};

use flow_engine::params::{ParamSpec, ParamType, check_params};
use flow_engine::{BuildContext, OperatorDescriptor};
use toml::{Spanned, Value};

/// A value of the right type for a parameter the test is not about.
fn ordinary(spec: &ParamSpec) -> Value {
    match &spec.ty {
        ParamType::Bool => Value::Boolean(false),
        ParamType::Integer => Value::Integer(spec.minimum.map_or(1, |m| m as i64)),
        ParamType::Number => Value::Float(spec.minimum.unwrap_or(1.0)),
        ParamType::String => Value::String("missing-file".into()),
        ParamType::Choice(options) => Value::String(options[0].clone()),
        ParamType::Array => Value::Array(Vec::new()),
        ParamType::Table => Value::Table(toml::Table::new()),
    }
}

/// The node's parameters: the required ones filled in, `name` set to `value`.
fn params(op: &OperatorDescriptor, name: &str, value: Value) -> Vec<(Spanned<String>, Spanned<Value>)> {
    let mut given: Vec<_> = op
        .params
        .iter()
        .filter(|s| s.required && s.name != name)
        .map(|s| (Spanned::new(0..1, s.name.clone()), Spanned::new(0..1, ordinary(s))))
        .collect();
    given.push((Spanned::new(0..1, name.to_string()), Spanned::new(2..3, value)));
    given
}

fn numeric(op: &OperatorDescriptor) -> impl Iterator<Item = &ParamSpec> {
    op.params.iter().filter(|s| matches!(s.ty, ParamType::Integer | ParamType::Number))
}

#[test]
fn non_finite_numbers_are_refused_at_their_key() {
    let registry = flow_operators::builtin_registry();
    let mut checked = 0;
    for op in registry.iter() {
        for spec in numeric(op) {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let errors = check_params(&op.params, &params(op, &spec.name, Value::Float(bad)), &op.name, 0..1);
                let error = errors
                    .iter()
                    .find(|d| d.message.contains(&format!("`{}`", spec.name)))
                    .unwrap_or_else(|| panic!("{}.{} = {bad} was accepted: {errors:?}", op.name, spec.name));
                assert_eq!(error.span, Some(2..3), "{}.{}: the error points at the value", op.name, spec.name);
                checked += 1;
            }
        }
    }
    assert!(checked > 100, "{checked} cases");
}

#[test]
fn extreme_numbers_are_refused_or_built_without_panicking() {
    let registry = flow_operators::builtin_registry();
    let dir = tempfile::tempdir().unwrap();
    let ctx = BuildContext::standalone("node", dir.path());
    for op in registry.iter() {
        for spec in numeric(op) {
            let extremes = match spec.ty {
                ParamType::Integer => vec![Value::Integer(i64::MAX), Value::Integer(i64::MIN), Value::Integer(-1)],
                _ => vec![Value::Float(1e300), Value::Float(-1e300), Value::Float(-1.0), Value::Float(1e-300)],
            };
            for value in extremes {
                let given = params(op, &spec.name, value.clone());
                if !check_params(&op.params, &given, &op.name, 0..1).is_empty() {
                    continue;
                }
                let table: toml::Table = given.into_iter().map(|(k, v)| (k.into_inner(), v.into_inner())).collect();
                let outcome = catch_unwind(AssertUnwindSafe(|| {
                    if op.factory.check(&table, &ctx).is_ok() {
                        drop(op.factory.build(&table, &ctx));
                    }
                }));
                assert!(outcome.is_ok(), "{}.{} = {value} panicked in check or build", op.name, spec.name);
            }
        }
    }
}
