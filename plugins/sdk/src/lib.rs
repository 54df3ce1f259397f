//! # flow-plugin-sdk
//!
//! Write a flow operator in Rust, build it as a `cdylib`, and load it with
//! `[plugins] paths = [...]` in a graph or `flow --plugin PATH`:
//!
//! ```no_run
//! use flow_plugin_sdk::{Emitter, Error, Message, Operator, Param, Params, Port, PortType};
//!
//! /// Drops scalars below a threshold.
//! struct AtLeast(f64);
//!
//! impl Operator for AtLeast {
//!     const NAME: &'static str = "example.at_least";
//!     const DOC: &'static str = "Forwards scalars of at least `min`.";
//!
//!     fn inputs() -> Vec<Port> { vec![Port::new("in", PortType::Scalar, "Numbers")] }
//!     fn outputs() -> Vec<Port> { vec![Port::new("out", PortType::Scalar, "The large ones")] }
//!     fn params() -> Vec<Param> { vec![Param::number("min", 0.0, "Smallest value kept")] }
//!
//!     fn new(params: &Params) -> Result<Self, Error> { Ok(Self(params.number("min")?)) }
//!
//!     fn process(&mut self, _input: usize, msg: &Message<'_>, out: &mut Emitter<'_>) -> Result<(), Error> {
//!         if let flow_plugin_sdk::Payload::Scalar(v) = msg.payload {
//!             if v >= self.0 {
//!                 out.send(0, &msg.payload)?;
//!             }
//!         }
//!         Ok(())
//!     }
//! }
//!
//! flow_plugin_sdk::export_plugin!("example", [AtLeast]);
//! ```
//!
//! Ports of flow's declared message types (`vo.status`, `gyroscope`, ...)
//! and of types the plugin declares itself are `PortType::Typed(name)`; their
//! messages arrive as `Payload::Typed` bytes (JSON for flow's own). Declare
//! the plugin's types in [`export_plugin!`] with [`TypeDecl`].
//!
//! Panics inside an operator are caught at the boundary and become that
//! node's error. Messages are borrowed views: forwarding an input image, or
//! emitting one built in [`Emitter::alloc`]'s buffer, copies no pixels.

#![warn(missing_docs)]

mod declare;
mod ffi;
mod message;

pub use declare::{Kind, Param, Params, Port, PortType, TypeDecl};
pub use ffi::{Emitter, PluginDecl, operator_decl};
pub use flow_plugin_abi as abi;
pub use message::{Image, Message, Payload, PixelFormat};

/// An operator's error; its text reaches the user with the node's name.
pub type Error = Box<dyn std::error::Error + Send + Sync>;

/// A plugin operator: the same shape as a built-in one.
pub trait Operator: Send + Sized + 'static {
    /// The name graphs use in `op = "..."`.
    const NAME: &'static str;
    /// What it does, shown by `flow list` and `flow inspect`.
    const DOC: &'static str;
    /// Transform (the default) or sink.
    const KIND: Kind = Kind::Transform;

    /// Input ports, by index.
    fn inputs() -> Vec<Port>;

    /// Output ports, by index.
    fn outputs() -> Vec<Port> {
        Vec::new()
    }

    /// Parameters, checked by `flow check` before `new` is called.
    fn params() -> Vec<Param> {
        Vec::new()
    }

    /// Builds a node from its parameters (defaults filled in).
    fn new(params: &Params) -> Result<Self, Error>;

    /// Handles one message from input `input`, in timestamp order across inputs.
    fn process(&mut self, input: usize, msg: &Message<'_>, out: &mut Emitter<'_>) -> Result<(), Error>;

    /// Called once when every input has ended.
    fn finish(&mut self, _out: &mut Emitter<'_>) -> Result<(), Error> {
        Ok(())
    }
}

/// Exports the plugin's two ABI symbols for the listed operator types, and
/// the message types they declare (`types = [TypeDecl::json(...), ...]`).
#[macro_export]
macro_rules! export_plugin {
    ($name:literal, [$($op:ty),+ $(,)?]) => {
        $crate::export_plugin!($name, [$($op),+], types = []);
    };
    ($name:literal, [$($op:ty),+ $(,)?], types = [$($ty:expr),* $(,)?]) => {
        /// The flow plugin ABI version this library speaks.
        #[unsafe(no_mangle)]
        pub extern "C" fn flow_plugin_abi_version() -> u32 {
            $crate::abi::ABI_VERSION
        }

        /// This library's operators.
        #[unsafe(no_mangle)]
        pub extern "C" fn flow_plugin_declare() -> *const $crate::abi::FlowPluginDecl {
            static DECL: ::std::sync::OnceLock<$crate::PluginDecl> = ::std::sync::OnceLock::new();
            DECL.get_or_init(|| {
                $crate::PluginDecl::new($name, vec![$($crate::operator_decl::<$op>()),+], &[$($ty),*])
            })
            .as_ptr()
        }
    };
}
