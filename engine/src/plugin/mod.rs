//! The plugin host: loads operator libraries through the versioned C ABI of
//! `flow-plugin-abi` and registers their operators like built-ins.
//!
//! The host checks the ABI version before anything else and refuses a
//! mismatched or malformed library with a message, never a crash. A library
//! stays loaded until the process exits: unloading code whose threads may
//! still run destructors is unsound, and a plugin's declaration lives in it.

mod convert;
mod node;

use std::ffi::{CString, c_char};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use flow_plugin_abi as abi;
use libloading::Library;

use crate::diagnostic::Diagnostic;
use crate::node::NodeImpl;
use crate::operator::{BuildContext, BuildError, Factory, NodeKind, OperatorDescriptor, PortSpec, Registry};
use crate::params::{ParamSpec, ParamType};
use crate::spec::GraphSpec;
use crate::types::{MessageType, TypeDecl};

/// Why a plugin library was refused.
#[derive(Debug, thiserror::Error)]
pub enum PluginError {
    /// The dynamic loader could not open it.
    #[error("cannot load plugin `{path}`: {reason}")]
    Open {
        /// The library.
        path: PathBuf,
        /// The loader's message.
        reason: String,
    },
    /// It lacks the version symbol: not a flow plugin.
    #[error("`{path}` is not a flow plugin: it does not export `flow_plugin_abi_version`")]
    NotAPlugin {
        /// The library.
        path: PathBuf,
    },
    /// It was built for another ABI version.
    #[error(
        "plugin `{path}` speaks flow plugin ABI version {found}, this flow speaks version {expected}: rebuild the plugin against this flow's flow-plugin-sdk (or flow_plugin.h)"
    )]
    Version {
        /// The library.
        path: PathBuf,
        /// Its version.
        found: u32,
        /// Ours.
        expected: u32,
    },
    /// Its declaration breaks the ABI's rules.
    #[error("plugin `{path}` declares something invalid: {reason}")]
    Invalid {
        /// The library.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Plugin node states created and not yet destroyed, and host buffers lent
/// to plugins and not yet freed: both return to zero after a run, which the
/// tests check.
static LIVE_STATES: AtomicUsize = AtomicUsize::new(0);
static LIVE_BUFFERS: AtomicUsize = AtomicUsize::new(0);

/// (plugin node states alive, plugin output buffers alive).
pub fn live_counts() -> (usize, usize) {
    (LIVE_STATES.load(Ordering::SeqCst), LIVE_BUFFERS.load(Ordering::SeqCst))
}

/// The largest buffer a plugin may ask the host for in one `alloc`, and the
/// longest byte run it may emit: 1 GiB, far more than any frame.
const MAX_ALLOC: usize = 1 << 30;

/// The most operators one library may declare, and ports and parameters one
/// operator may: far above any real plugin, and a bound on what a corrupt
/// declaration can make the host read.
const MAX_OPERATORS: u32 = 4096;
const MAX_PORTS: u32 = 64;
const MAX_PARAMS: u32 = 256;
/// The longest string (name, doc, default) read from a declaration, bytes.
const MAX_TEXT: usize = 64 * 1024;

/// An operator's entry points, checked non-null when the library is loaded.
#[derive(Clone, Copy)]
pub(super) struct EntryPoints {
    pub(super) kind: u32,
    pub(super) create: abi::CreateFn,
    pub(super) process: abi::ProcessFn,
    pub(super) finish: Option<abi::FinishFn>,
    pub(super) destroy: abi::DestroyFn,
}

/// One plugin operator: its library, its entry points and its parameters' ABI types.
struct PluginOperator {
    library: Arc<Library>,
    entry: EntryPoints,
    name: String,
    params: Vec<(ParamSpec, u32, abi::FlowParamValue)>,
}

// SAFETY: the default values' string pointers point into the library's
// static data, which is immutable and lives as long as `library`.
unsafe impl Send for PluginOperator {}
// SAFETY: as for Send: nothing in it is ever written.
unsafe impl Sync for PluginOperator {}

/// Every library loaded so far, by canonical path: each is opened once and
/// never closed.
static LOADED: Mutex<Vec<(PathBuf, Arc<Library>)>> = Mutex::new(Vec::new());

fn open(path: &Path) -> Result<Arc<Library>, PluginError> {
    let open_error = |reason: String| PluginError::Open { path: path.to_owned(), reason };
    let canonical = path
        .canonicalize()
        .map_err(|_| open_error("no such file; build the plugin first (see docs/plugins.md)".into()))?;
    let mut loaded = LOADED.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((_, library)) = loaded.iter().find(|(p, _)| *p == canonical) {
        return Ok(library.clone());
    }
    // SAFETY: loading a library runs its initialisers; a plugin is code the
    // user chose to run, like the flow binary itself.
    let library = Arc::new(unsafe { Library::new(&canonical) }.map_err(|e| open_error(e.to_string()))?);
    loaded.push((canonical, library.clone()));
    Ok(library)
}

/// Loads a plugin library and describes its operators.
pub fn load(path: &Path) -> Result<Vec<OperatorDescriptor>, PluginError> {
    let library = open(path)?;
    // SAFETY: the symbol's signature is fixed by the ABI.
    let version: libloading::Symbol<'_, abi::VersionFn> =
        unsafe { library.get(abi::VERSION_SYMBOL) }.map_err(|_| PluginError::NotAPlugin { path: path.to_owned() })?;
    // SAFETY: the symbol has the ABI's signature; it takes nothing and returns a number.
    let found = unsafe { version() };
    if found != abi::ABI_VERSION {
        return Err(PluginError::Version { path: path.to_owned(), found, expected: abi::ABI_VERSION });
    }
    let invalid = |reason: String| PluginError::Invalid { path: path.to_owned(), reason };
    // SAFETY: the symbol's signature is fixed by the ABI.
    let declare: libloading::Symbol<'_, abi::DeclareFn> = unsafe { library.get(abi::DECLARE_SYMBOL) }
        .map_err(|_| invalid("it does not export `flow_plugin_declare`".into()))?;
    // SAFETY: the ABI promises a declaration that lives as long as the library.
    let plugin = unsafe { declare().as_ref() }.ok_or_else(|| invalid("flow_plugin_declare returned null".into()))?;
    declare_types(path, plugin).map_err(invalid)?;
    // SAFETY: the declaration promises `operator_count` operators.
    let operators =
        unsafe { slice(plugin.operators, plugin.operator_count, MAX_OPERATORS, "operators") }.map_err(invalid)?;
    let described: Vec<OperatorDescriptor> =
        operators.iter().map(|decl| describe(path, &library, decl).map_err(invalid)).collect::<Result<_, _>>()?;
    unique(described.iter().map(|op| op.name.as_str()), "operators").map_err(invalid)?;
    Ok(described)
}

/// The most message types one library may declare, and the largest schema, bytes.
const MAX_TYPES: u32 = 256;
const MAX_SCHEMA: u64 = 1 << 20;

/// Declares the plugin's message types, so its ports can name them.
fn declare_types(path: &Path, plugin: &abi::FlowPluginDecl) -> Result<(), String> {
    // SAFETY: the declaration promises `type_count` types.
    let decls = unsafe { slice(plugin.types, plugin.type_count, MAX_TYPES, "message types") }?;
    let mut names = Vec::new();
    for t in decls {
        let name = name(t.name, "a message type name")?;
        if t.schema_len > MAX_SCHEMA || (t.schema_len > 0 && t.schema.is_null()) {
            return Err(format!("type `{name}` has a schema of {} bytes at {:?}", t.schema_len, t.schema));
        }
        let schema = if t.schema_len == 0 {
            Vec::new()
        } else {
            // SAFETY: checked non-null; the declaration promises `schema_len` bytes.
            unsafe { std::slice::from_raw_parts(t.schema, t.schema_len as usize) }.to_vec()
        };
        let decl = TypeDecl {
            schema_name: name_or(t.schema_name, &name, "a schema name")?,
            schema_encoding: optional_text(t.schema_encoding, "a schema encoding")?,
            schema,
            message_encoding: name_or(t.message_encoding, "json", "a message encoding")?,
            topic: name_or(t.topic, &format!("/{name}"), "a topic")?,
            capacity: 256,
            origin: path.display().to_string(),
            name,
        };
        names.push(decl.name.clone());
        MessageType::declare(decl).map_err(|e| e.to_string())?;
    }
    unique(names.iter().map(String::as_str), "message types")
}

/// An optional declared string, `default` where it is null or empty.
fn name_or(ptr: *const c_char, default: &str, what: &str) -> Result<String, String> {
    let text = optional_text(ptr, what)?;
    Ok(if text.is_empty() { default.to_owned() } else { text })
}

/// Fails on the first name that appears twice among `what` (a plural).
fn unique<'a>(names: impl Iterator<Item = &'a str>, what: &str) -> Result<(), String> {
    let mut seen = std::collections::HashSet::new();
    for name in names {
        if !seen.insert(name) {
            return Err(format!("two {what} are called `{name}`"));
        }
    }
    Ok(())
}

/// Loads every library of a graph's `[plugins]` table into `registry`;
/// returns the problems, pointing at the paths.
pub fn load_for_graph(spec: &GraphSpec, registry: &mut Registry) -> Vec<Diagnostic> {
    let mut problems = Vec::new();
    for path in &spec.plugins {
        let resolved = spec.file.dir().join(path.get_ref());
        let result = load(&resolved)
            .map_err(|e| e.to_string())
            .and_then(|ops| ops.into_iter().try_for_each(|op| registry.add(op)).map_err(|e| e.to_string()));
        if let Err(message) = result {
            problems.push(
                Diagnostic::at(path.span(), message)
                    .help("plugin paths resolve from the graph file's folder; docs/plugins.md says how to build one"),
            );
        }
    }
    problems
}

/// Loads a library named on the command line (`flow --plugin PATH`) into `registry`.
pub fn load_into(registry: &mut Registry, path: &Path) -> Result<usize, Box<dyn std::error::Error + Send + Sync>> {
    let operators = load(path)?;
    let count = operators.len();
    for op in operators {
        registry.add(op)?;
    }
    Ok(count)
}

/// # Safety
/// `ptr` must point to `count` valid items (or be anything when `count` is 0).
unsafe fn slice<'a, T>(ptr: *const T, count: u32, max: u32, what: &str) -> Result<&'a [T], String> {
    match (count, ptr.is_null()) {
        (0, _) => Ok(&[]),
        (n, _) if n > max => Err(format!("it declares {n} {what}, more than the {max} allowed")),
        (_, true) => Err(format!("a list of {count} {what} is a null pointer")),
        // SAFETY: the caller promises `count` items.
        _ => Ok(unsafe { std::slice::from_raw_parts(ptr, count as usize) }),
    }
}

/// # Safety
/// `ptr` must be null or a NUL-terminated string.
unsafe fn text(ptr: *const c_char, what: &str) -> Result<String, String> {
    if ptr.is_null() {
        return Err(format!("{what} is null"));
    }
    // Bounded: a string whose NUL is not within MAX_TEXT bytes is refused
    // rather than read on through the library's memory.
    // SAFETY: the ABI requires NUL-terminated strings, so every byte up to the NUL is readable.
    let len = (0..MAX_TEXT)
        .find(|&i| unsafe { *ptr.add(i) } == 0)
        .ok_or_else(|| format!("{what} is longer than {MAX_TEXT} bytes (or lacks its NUL)"))?;
    // SAFETY: the `len` bytes before the NUL were just read.
    let bytes = unsafe { std::slice::from_raw_parts(ptr.cast::<u8>(), len) };
    std::str::from_utf8(bytes).map(str::to_owned).map_err(|_| format!("{what} is not UTF-8"))
}

/// A name graphs write: non-empty, no NUL, no surrounding blanks.
fn name(ptr: *const c_char, what: &str) -> Result<String, String> {
    // SAFETY: declarations hold NUL-terminated strings or null.
    let name = unsafe { text(ptr, what) }?;
    if name.trim().is_empty() || name.trim() != name {
        return Err(format!("{what} `{name}` is empty or has blanks around it"));
    }
    Ok(name)
}

/// An optional string: null reads as empty.
fn optional_text(ptr: *const c_char, what: &str) -> Result<String, String> {
    // SAFETY: declarations hold NUL-terminated strings or null.
    if ptr.is_null() { Ok(String::new()) } else { unsafe { text(ptr, what) } }
}

fn ports(ptr: *const abi::FlowPortDecl, count: u32, op: &str, what: &str) -> Result<Vec<PortSpec>, String> {
    // SAFETY: the declaration promises `count` ports.
    let decls = unsafe { slice(ptr, count, MAX_PORTS, what) }?;
    let ports = decls
        .iter()
        .map(|p| {
            let name = name(p.name, &format!("a port name of `{op}`"))?;
            let same_as = (!p.same_as.is_null()).then(|| optional_text(p.same_as, "same_as")).transpose()?;
            let type_name = optional_text(p.type_name, "a port's type_name")?;
            let ty = convert::port_from_code(p.port_type, Some(&type_name))
                .map_err(|e| format!("port `{name}` of `{op}`: {e}"))?;
            Ok(PortSpec {
                required: p.required != 0,
                same_as: same_as.map(Into::into),
                ..PortSpec::named(name.into(), ty, optional_text(p.doc, "a port doc")?.into())
            })
        })
        .collect::<Result<Vec<_>, String>>()?;
    unique(ports.iter().map(|p| p.name.as_ref()), &format!("{what} of `{op}`")).map(|_| ports)
}

/// The operator's entry points, refused if a required one is null.
fn entry_points(decl: &abi::FlowOperatorDecl, op: &str) -> Result<EntryPoints, String> {
    let missing = |which: &str| format!("operator `{op}` has no `{which}` function (a null pointer)");
    Ok(EntryPoints {
        kind: decl.kind,
        create: decl.create.ok_or_else(|| missing("create"))?,
        process: decl.process.ok_or_else(|| missing("process"))?,
        finish: decl.finish,
        destroy: decl.destroy.ok_or_else(|| missing("destroy"))?,
    })
}

fn describe(path: &Path, library: &Arc<Library>, decl: &abi::FlowOperatorDecl) -> Result<OperatorDescriptor, String> {
    let name = name(decl.name, "an operator name")?;
    let doc = optional_text(decl.doc, "an operator doc")?;
    let kind = match decl.kind {
        abi::kind::TRANSFORM => NodeKind::Transform,
        abi::kind::SINK => NodeKind::Sink,
        other => return Err(format!("operator `{name}` has unknown kind {other} (1: transform, 2: sink)")),
    };
    let entry = entry_points(decl, &name)?;
    let inputs = ports(decl.inputs, decl.input_count, &name, "inputs")?;
    let outputs = ports(decl.outputs, decl.output_count, &name, "outputs")?;
    for output in &outputs {
        if let Some(input) = &output.same_as
            && !inputs.iter().any(|i| &i.name == input)
        {
            return Err(format!("output `{}` of `{name}` follows input `{input}`, which does not exist", output.name));
        }
    }
    // SAFETY: the declaration promises `param_count` parameters.
    let params = unsafe { slice(decl.params, decl.param_count, MAX_PARAMS, "parameters") }?
        .iter()
        .map(|p| param(p, &name))
        .collect::<Result<Vec<_>, String>>()?;
    unique(params.iter().map(|(spec, _, _)| spec.name.as_str()), &format!("parameters of `{name}`"))?;
    if let Some((reserved, _, _)) =
        params.iter().find(|(spec, _, _)| ["op", "inputs", "on_error"].contains(&spec.name.as_str()))
    {
        return Err(format!("parameter `{}` of `{name}` is a key every node has", reserved.name));
    }
    let factory = PluginOperator { library: library.clone(), entry, name: name.clone(), params: params.clone() };
    Ok(OperatorDescriptor {
        name,
        doc,
        kind,
        inputs,
        outputs,
        params: params.into_iter().map(|(spec, _, _)| spec).collect(),
        origin: path.display().to_string(),
        factory: Arc::new(factory),
    })
}

fn param(p: &abi::FlowParamDecl, op: &str) -> Result<(ParamSpec, u32, abi::FlowParamValue), String> {
    let name = name(p.name, &format!("a parameter name of `{op}`"))?;
    let d = &p.default_value;
    let (ty, default) = match p.param_type {
        abi::param_type::BOOL => (ParamType::Bool, (d.boolean != 0).to_string()),
        abi::param_type::INTEGER => (ParamType::Integer, d.integer.to_string()),
        abi::param_type::NUMBER => (ParamType::Number, format!("{:?}", d.number)),
        abi::param_type::STRING => (ParamType::String, format!("{:?}", optional_text(d.string, "a default")?)),
        other => return Err(format!("parameter `{name}` of `{op}` has unknown type {other}")),
    };
    let bound = |has: u32, value: f64, which: &str| match (has != 0, value.is_finite()) {
        (false, _) => Ok(None),
        (true, true) => Ok(Some(value)),
        (true, false) => Err(format!("parameter `{name}` of `{op}` has a {which} of {value}")),
    };
    let spec = ParamSpec {
        required: p.required != 0,
        default: (p.required == 0).then_some(default),
        doc: optional_text(p.doc, "a parameter doc")?,
        minimum: bound(p.has_minimum, p.minimum, "minimum")?,
        maximum: bound(p.has_maximum, p.maximum, "maximum")?,
        ..ParamSpec::new(name.clone(), ty)
    };
    Ok((spec, p.param_type, p.default_value))
}

impl PluginOperator {
    /// The parameter values for `create`, defaults filled in, with the
    /// strings they point to.
    fn values(&self, params: &toml::Table) -> Result<(Vec<abi::FlowParam>, Vec<CString>), BuildError> {
        let mut strings = Vec::new();
        let mut values = Vec::new();
        for (spec, ty, default) in &self.params {
            let mut value = *default;
            if let Some(given) = params.get(&spec.name) {
                let wrong = || BuildError::param(&spec.name, format!("`{}` must be {}", spec.name, spec.ty));
                match *ty {
                    abi::param_type::BOOL => value.boolean = given.as_bool().ok_or_else(wrong)? as u32,
                    abi::param_type::INTEGER => value.integer = given.as_integer().ok_or_else(wrong)?,
                    abi::param_type::NUMBER => {
                        value.number = given.as_float().or(given.as_integer().map(|i| i as f64)).ok_or_else(wrong)?
                    }
                    _ => {
                        let text = CString::new(given.as_str().ok_or_else(wrong)?)
                            .map_err(|_| BuildError::param(&spec.name, "strings may not contain NUL"))?;
                        value.string = text.as_ptr();
                        strings.push(text);
                    }
                }
            }
            let name = CString::new(spec.name.as_str()).expect("names come from C strings");
            values.push(abi::FlowParam { name: name.as_ptr(), value });
            strings.push(name);
        }
        Ok((values, strings))
    }
}

impl Factory for PluginOperator {
    fn check(&self, params: &toml::Table, _ctx: &BuildContext) -> Result<(), BuildError> {
        self.values(params).map(|_| ())
    }

    fn build(&self, params: &toml::Table, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let (values, _strings) = self.values(params)?;
        node::create(self.library.clone(), self.entry, &self.name, &values)
    }
}
