//! # flow-engine
//!
//! The core of flow: graph files ([`spec`]) and graphs built in code
//! ([`builder`]), their checking against the operators ([`plan`]), typed
//! messages ([`payload`], [`message`]) and the types operators and plugins
//! declare ([`types`]), named ports ([`ports`]), bounded edge queues
//! ([`queue`]), the timestamp-ordered input merge, the thread-per-node
//! [`scheduler`], the plugin host ([`plugin`]) and the [`metrics`] every run
//! reports.
//!
//! It knows no concrete operator and never depends on OpenCV: built-in
//! operators live in `flow-operators`, custom ones in plugins; both register
//! an [`operator::OperatorDescriptor`] in a [`operator::Registry`], and
//! declare the message types they add where they live.

#![warn(missing_docs)]

pub mod builder;
pub mod diagnostic;
pub mod dot;
pub mod files;
pub mod live;
mod merge;
pub mod message;
pub mod metrics;
pub mod node;
pub mod operator;
mod pacing;
pub mod params;
pub mod payload;
pub mod plan;
pub mod plugin;
pub mod ports;
pub mod queue;
pub mod scheduler;
pub mod spec;
mod task;
pub mod types;

pub use builder::GraphBuilder;
pub use diagnostic::{Diagnostic, Diagnostics, SourceFile};
pub use message::{Clock, Header, Message, Timestamp};
pub use node::{NodeError, NodeImpl, Outputs, Sink, Source, SourceStatus, StopToken, Transform};
pub use operator::{
    BuildContext, BuildError, BuiltinOperator, NodeKind, OperatorDescriptor, PortSpec, Problems, Registry,
};
pub use payload::{Payload, PortType};
pub use plan::{Plan, compile};
pub use ports::{PortIndex, Ports};
pub use scheduler::{RunOptions, Running, StartError, run, start};
pub use spec::{GraphSpec, LoadError};
pub use types::{MessageKind, MessageType, Typed};
