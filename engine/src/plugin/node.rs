//! A running plugin operator: calls across the boundary, the emitter the
//! plugin sends through, and the buffers lent to it.

use std::ffi::{CStr, c_void};
use std::sync::Arc;
use std::sync::atomic::Ordering;

use bytes::Bytes;
use flow_plugin_abi as abi;
use libloading::Library;

use super::convert::{Buffers, Kept, buffers_of, clock_from_code, payload_from_abi, slice_of, to_abi};
use super::{EntryPoints, LIVE_BUFFERS, LIVE_STATES, MAX_ALLOC};

use crate::message::{Message, Timestamp};
use crate::node::{NodeError, NodeImpl, Outputs, Sink, Transform};
use crate::operator::BuildError;

/// The plugin reported an error, or broke the ABI while emitting.
#[derive(Debug, thiserror::Error)]
#[error("plugin operator `{op}`: {message}")]
pub struct PluginCallError {
    op: String,
    message: String,
}

fn error_text(error: &abi::FlowError) -> String {
    // SAFETY: c_char and u8 have the same layout.
    let bytes: &[u8] = unsafe { std::slice::from_raw_parts(error.message.as_ptr().cast(), error.message.len()) };
    match CStr::from_bytes_until_nul(bytes) {
        Ok(text) if !text.is_empty() => text.to_string_lossy().into_owned(),
        _ => "it failed without saying why".into(),
    }
}

fn no_error() -> abi::FlowError {
    abi::FlowError { message: [0; 512] }
}

/// Creates a node's plugin state.
pub(super) fn create(
    library: Arc<Library>,
    entry: EntryPoints,
    name: &str,
    params: &[abi::FlowParam],
) -> Result<NodeImpl, BuildError> {
    let mut error = no_error();
    // SAFETY: `create` lives as long as `library`, which we hold; `params`
    // and the strings they point to outlive the call.
    let state = unsafe { (entry.create)(params.as_ptr(), params.len() as u32, &mut error) };
    if state.is_null() {
        return Err(BuildError::new(format!("plugin operator `{name}` could not start: {}", error_text(&error))));
    }
    LIVE_STATES.fetch_add(1, Ordering::SeqCst);
    let node = PluginNode { library, entry, state, name: name.to_owned() };
    Ok(if entry.kind == abi::kind::SINK { NodeImpl::Sink(Box::new(node)) } else { NodeImpl::Transform(Box::new(node)) })
}

struct PluginNode {
    /// Keeps the code behind `entry` and `state` loaded; dropped after `destroy`.
    library: Arc<Library>,
    entry: EntryPoints,
    state: *mut c_void,
    name: String,
}

// SAFETY: the ABI requires operator state that may move between threads,
// and the engine never calls one node from two threads at once.
unsafe impl Send for PluginNode {}

impl Drop for PluginNode {
    fn drop(&mut self) {
        // SAFETY: `state` came from this operator's `create`, and is destroyed once.
        unsafe { (self.entry.destroy)(self.state) };
        LIVE_STATES.fetch_sub(1, Ordering::SeqCst);
        let _ = &self.library;
    }
}

/// A host buffer lent to a plugin, counted while alive.
struct LentBuffer(Vec<u8>);

impl AsRef<[u8]> for LentBuffer {
    fn as_ref(&self) -> &[u8] {
        &self.0
    }
}

impl Drop for LentBuffer {
    fn drop(&mut self) {
        LIVE_BUFFERS.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A lent buffer: still the plugin's to fill, or shared once emitted.
enum Lent {
    Filling(LentBuffer),
    Shared(Bytes),
    Taken,
}

/// What the emitter callbacks reach through their context pointer.
struct EmitContext<'a> {
    outputs: Option<&'a mut Outputs>,
    input: Option<&'a Message>,
    lent: Vec<Lent>,
    failure: Option<String>,
}

impl Buffers for EmitContext<'_> {
    fn share(&mut self, ptr: *const u8, len: usize) -> Option<Bytes> {
        if let Some(shared) =
            self.input.into_iter().flat_map(|m| buffers_of(&m.payload)).find_map(|b| slice_of(b, ptr, len))
        {
            return Some(shared);
        }
        for lent in &mut self.lent {
            if let Lent::Filling(buffer) = lent {
                let range = buffer.0.as_ptr_range();
                if range.contains(&ptr) {
                    let Lent::Filling(buffer) = std::mem::replace(lent, Lent::Taken) else { unreachable!() };
                    *lent = Lent::Shared(Bytes::from_owner(buffer));
                }
            }
            if let Lent::Shared(bytes) = lent
                && let Some(shared) = slice_of(bytes, ptr, len)
            {
                return Some(shared);
            }
        }
        None
    }
}

impl EmitContext<'_> {
    fn emit(&mut self, port: u32, raw: &abi::FlowMessage) -> Result<(), String> {
        // SAFETY: the ABI requires the field named by payload_type to be set.
        let payload = unsafe { payload_from_abi(raw, self) }?;
        let outputs = self.outputs.as_deref_mut().ok_or("a sink cannot emit")?;
        let sent = if raw.header.flags & abi::header_flags::EXPLICIT_STAMP != 0 {
            let stamp = Timestamp { nanos: raw.header.stamp_ns, clock: clock_from_code(raw.header.clock)? };
            outputs.send_at(port as usize, stamp, payload)
        } else {
            outputs.send(port as usize, payload)
        };
        sent.map_err(|e| e.to_string())
    }
}

unsafe extern "C" fn emit(context: *mut c_void, port: u32, message: *const abi::FlowMessage) -> i32 {
    // SAFETY: `context` is the EmitContext of the call in progress.
    let ctx = unsafe { &mut *context.cast::<EmitContext<'_>>() };
    // SAFETY: the plugin passes null or a message valid for the call.
    let Some(message) = (unsafe { message.as_ref() }) else {
        ctx.failure.get_or_insert("emitted a null message".into());
        return abi::status::ERROR;
    };
    match ctx.emit(port, message) {
        Ok(()) => abi::status::OK,
        Err(error) => {
            ctx.failure.get_or_insert(error);
            abi::status::ERROR
        }
    }
}

unsafe extern "C" fn alloc(context: *mut c_void, len: u64) -> abi::FlowBuffer {
    // SAFETY: `context` is the EmitContext of the call in progress.
    let ctx = unsafe { &mut *context.cast::<EmitContext<'_>>() };
    let refused = abi::FlowBuffer { data: std::ptr::null_mut(), len: 0 };
    // The header promises NULL on failure: a size beyond the limit, or one
    // the allocator refuses, is refused here rather than aborting the host.
    let Some(len) = usize::try_from(len).ok().filter(|&len| len <= MAX_ALLOC) else { return refused };
    let mut bytes = Vec::new();
    if bytes.try_reserve_exact(len).is_err() {
        return refused;
    }
    bytes.resize(len, 0);
    LIVE_BUFFERS.fetch_add(1, Ordering::SeqCst);
    let mut buffer = LentBuffer(bytes);
    // The heap block does not move when the Vec does, so the pointer stays valid.
    let data = buffer.0.as_mut_ptr();
    ctx.lent.push(Lent::Filling(buffer));
    abi::FlowBuffer { data, len: len as u64 }
}

impl PluginNode {
    /// Calls `process` (with an input) or `finish` (without), turning a
    /// reported error or a broken emit into this node's error.
    fn call(&mut self, input: Option<(usize, &Message)>, outputs: Option<&mut Outputs>) -> Result<(), NodeError> {
        let mut kept = Kept::default();
        let view = input
            .map(|(_, msg)| to_abi(msg, &mut kept))
            .transpose()
            .map_err(|message| PluginCallError { op: self.name.clone(), message })?;
        let mut ctx = EmitContext { outputs, input: input.map(|(_, m)| m), lent: Vec::new(), failure: None };
        let mut emitter = abi::FlowEmitter { context: (&raw mut ctx).cast(), emit, alloc };
        let mut error = no_error();
        // SAFETY: the state belongs to this declaration; everything passed
        // lives until the call returns.
        let status = unsafe {
            match (&view, input) {
                (Some(view), Some((port, _))) => {
                    (self.entry.process)(self.state, port as u32, view, &mut emitter, &mut error)
                }
                _ => match self.entry.finish {
                    Some(finish) => finish(self.state, &mut emitter, &mut error),
                    None => abi::status::OK,
                },
            }
        };
        let failure = ctx.failure.take();
        drop(ctx);
        match (status, failure) {
            (_, Some(message)) => Err(PluginCallError { op: self.name.clone(), message }.into()),
            (abi::status::OK, None) => Ok(()),
            (_, None) => Err(PluginCallError { op: self.name.clone(), message: error_text(&error) }.into()),
        }
    }
}

impl Transform for PluginNode {
    fn process(&mut self, input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        self.call(Some((input, msg)), Some(out))
    }

    fn finish(&mut self, out: &mut Outputs) -> Result<(), NodeError> {
        self.call(None, Some(out))
    }

    /// A plugin stamps its outputs itself.
    fn sends_input_stamps(&self) -> bool {
        false
    }
}

impl Sink for PluginNode {
    fn consume(&mut self, input: usize, msg: &Message) -> Result<(), NodeError> {
        self.call(Some((input, msg)), None)
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        self.call(None, None)
    }
}
