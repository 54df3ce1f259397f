//! Declaring ports and parameters, and reading parameter values.

use std::ffi::{CStr, c_char};

use flow_plugin_abi as abi;

use crate::Error;

/// What a port carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PortType {
    /// A stereo pair.
    Stereo = abi::port_type::STEREO,
    /// An image.
    Image = abi::port_type::IMAGE,
    /// A disparity map.
    Disparity = abi::port_type::DISPARITY,
    /// A pose.
    Pose = abi::port_type::POSE,
    /// An orientation.
    Orientation = abi::port_type::ORIENTATION,
    /// An acceleration.
    Acceleration = abi::port_type::ACCELERATION,
    /// A GPS fix.
    Gps = abi::port_type::GPS,
    /// A point cloud.
    PointCloud = abi::port_type::POINTCLOUD,
    /// A frame verdict.
    Verdict = abi::port_type::VERDICT,
    /// Bytes with a schema name.
    Bytes = abi::port_type::BYTES,
    /// A number.
    Scalar = abi::port_type::SCALAR,
    /// Anything (inputs; outputs made with [`Port::like`]).
    Any = abi::port_type::ANY,
}

/// Transform or sink.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Kind {
    /// Inputs and outputs.
    Transform = abi::kind::TRANSFORM,
    /// Inputs only.
    Sink = abi::kind::SINK,
}

/// A declared port.
#[derive(Debug, Clone)]
pub struct Port {
    pub(crate) name: &'static str,
    pub(crate) ty: PortType,
    pub(crate) required: bool,
    pub(crate) same_as: Option<&'static str>,
    pub(crate) doc: &'static str,
}

impl Port {
    /// A port of a fixed type (required, if an input).
    pub fn new(name: &'static str, ty: PortType, doc: &'static str) -> Self {
        Self { name, ty, required: true, same_as: None, doc }
    }

    /// An output carrying whatever type input `input` receives.
    pub fn like(name: &'static str, input: &'static str, doc: &'static str) -> Self {
        Self { name, ty: PortType::Any, required: true, same_as: Some(input), doc }
    }

    /// An input the graph may leave unfed.
    pub fn optional(mut self) -> Self {
        self.required = false;
        self
    }
}

#[derive(Debug, Clone)]
pub(crate) enum Default {
    Bool(bool),
    Integer(i64),
    Number(f64),
    Text(&'static str),
}

/// A declared parameter.
#[derive(Debug, Clone)]
pub struct Param {
    pub(crate) name: &'static str,
    pub(crate) default: Default,
    pub(crate) required: bool,
    pub(crate) range: (Option<f64>, Option<f64>),
    pub(crate) doc: &'static str,
}

impl Param {
    fn with(name: &'static str, default: Default, doc: &'static str) -> Self {
        Self { name, default, required: false, range: (None, None), doc }
    }

    /// A boolean with a default.
    pub fn boolean(name: &'static str, default: bool, doc: &'static str) -> Self {
        Self::with(name, Default::Bool(default), doc)
    }

    /// An integer with a default.
    pub fn integer(name: &'static str, default: i64, doc: &'static str) -> Self {
        Self::with(name, Default::Integer(default), doc)
    }

    /// A number with a default.
    pub fn number(name: &'static str, default: f64, doc: &'static str) -> Self {
        Self::with(name, Default::Number(default), doc)
    }

    /// A string with a default.
    pub fn string(name: &'static str, default: &'static str, doc: &'static str) -> Self {
        Self::with(name, Default::Text(default), doc)
    }

    /// The graph must give it (the default is then only its type).
    pub fn required(mut self) -> Self {
        self.required = true;
        self
    }

    /// Allowed values, for numbers and integers.
    pub fn range(mut self, min: f64, max: f64) -> Self {
        self.range = (Some(min), Some(max));
        self
    }

    /// Smallest allowed value.
    pub fn min(mut self, min: f64) -> Self {
        self.range.0 = Some(min);
        self
    }
}

/// A parameter value as `new` receives it.
#[derive(Debug, Clone, PartialEq)]
enum Value {
    Bool(bool),
    Integer(i64),
    Number(f64),
    Text(String),
}

/// The parameters a node was given, defaults filled in.
#[derive(Debug, Clone, Default)]
pub struct Params(Vec<(String, Value)>);

impl Params {
    /// Reads what the host passed, typed by the declarations.
    ///
    /// # Safety
    /// `raw` must point to `count` parameters with valid names and strings.
    pub(crate) unsafe fn from_raw(raw: *const abi::FlowParam, count: u32, declared: &[Param]) -> Self {
        let given = if count == 0 || raw.is_null() {
            &[][..]
        } else {
            // SAFETY: the caller promises `count` parameters.
            unsafe { std::slice::from_raw_parts(raw, count as usize) }
        };
        let text = |ptr: *const c_char| {
            // SAFETY: the host passes NUL-terminated strings.
            if ptr.is_null() { String::new() } else { unsafe { CStr::from_ptr(ptr) }.to_string_lossy().into_owned() }
        };
        Self(
            given
                .iter()
                .filter_map(|p| {
                    let name = text(p.name);
                    let decl = declared.iter().find(|d| d.name == name)?;
                    let value = match decl.default {
                        Default::Bool(_) => Value::Bool(p.value.boolean != 0),
                        Default::Integer(_) => Value::Integer(p.value.integer),
                        Default::Number(_) => Value::Number(p.value.number),
                        Default::Text(_) => Value::Text(text(p.value.string)),
                    };
                    Some((name, value))
                })
                .collect(),
        )
    }

    fn get(&self, name: &str) -> Result<&Value, Error> {
        self.0.iter().find(|(n, _)| n == name).map(|(_, v)| v).ok_or_else(|| format!("no parameter `{name}`").into())
    }

    /// A boolean parameter.
    pub fn boolean(&self, name: &str) -> Result<bool, Error> {
        match self.get(name)? {
            Value::Bool(b) => Ok(*b),
            other => Err(format!("`{name}` is {other:?}, not a boolean").into()),
        }
    }

    /// An integer parameter.
    pub fn integer(&self, name: &str) -> Result<i64, Error> {
        match self.get(name)? {
            Value::Integer(i) => Ok(*i),
            other => Err(format!("`{name}` is {other:?}, not an integer").into()),
        }
    }

    /// A number parameter.
    pub fn number(&self, name: &str) -> Result<f64, Error> {
        match self.get(name)? {
            Value::Number(n) => Ok(*n),
            other => Err(format!("`{name}` is {other:?}, not a number").into()),
        }
    }

    /// A string parameter.
    pub fn string(&self, name: &str) -> Result<&str, Error> {
        match self.get(name)? {
            Value::Text(s) => Ok(s),
            other => Err(format!("`{name}` is {other:?}, not a string").into()),
        }
    }
}
