//! Declaring ports and parameters, and reading parameter values.

use std::ffi::{CStr, c_char};

use flow_plugin_abi as abi;

use crate::Error;

/// What a port carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PortType {
    /// A stereo pair.
    Stereo,
    /// An image.
    Image,
    /// A disparity map.
    Disparity,
    /// A pose.
    Pose,
    /// An orientation.
    Orientation,
    /// An acceleration.
    Acceleration,
    /// A GPS fix.
    Gps,
    /// A point cloud.
    PointCloud,
    /// Bytes with a schema name.
    Bytes,
    /// A number.
    Scalar,
    /// Anything (inputs; outputs made with [`Port::like`]).
    Any,
    /// A declared message type, by name: one of flow's (`gyroscope`,
    /// `vo.status`, ... as `flow list` shows them) or one the plugin declares
    /// with [`TypeDecl`].
    Typed(&'static str),
}

impl PortType {
    /// The ABI code (and, for declared types, the type's name).
    pub(crate) fn code(self) -> (u32, Option<&'static str>) {
        use abi::port_type as c;
        let code = match self {
            PortType::Stereo => c::STEREO,
            PortType::Image => c::IMAGE,
            PortType::Disparity => c::DISPARITY,
            PortType::Pose => c::POSE,
            PortType::Orientation => c::ORIENTATION,
            PortType::Acceleration => c::ACCELERATION,
            PortType::Gps => c::GPS,
            PortType::PointCloud => c::POINTCLOUD,
            PortType::Bytes => c::BYTES,
            PortType::Scalar => c::SCALAR,
            PortType::Any => c::ANY,
            PortType::Typed(name) => return (c::TYPED, Some(name)),
        };
        (code, None)
    }
}

/// A message type the plugin declares: its messages are bytes in
/// `message_encoding`, described by `schema`, recorded on `topic`.
#[derive(Debug, Clone)]
pub struct TypeDecl {
    pub(crate) name: &'static str,
    pub(crate) schema_name: &'static str,
    pub(crate) schema_encoding: &'static str,
    pub(crate) schema: &'static [u8],
    pub(crate) message_encoding: &'static str,
    pub(crate) topic: &'static str,
}

impl TypeDecl {
    /// A type whose messages are JSON, described by a JSON schema; it
    /// records on topic `/NAME`. Another plugin declaring the same name must
    /// declare the same schema.
    pub fn json(name: &'static str, schema_name: &'static str, json_schema: &'static str) -> Self {
        Self {
            name,
            schema_name,
            schema_encoding: "jsonschema",
            schema: json_schema.as_bytes(),
            message_encoding: "json",
            topic: "",
        }
    }

    /// Records on `topic` instead of `/NAME`.
    pub fn topic(mut self, topic: &'static str) -> Self {
        self.topic = topic;
        self
    }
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
