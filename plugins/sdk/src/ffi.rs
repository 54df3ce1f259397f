//! The boundary: declarations built from an [`Operator`]'s description, and
//! the `extern "C"` functions that call it, catching panics.

use std::ffi::{CString, c_char, c_void};
use std::marker::PhantomData;
use std::panic::{AssertUnwindSafe, catch_unwind};

use flow_plugin_abi as abi;

use crate::declare::{Default, Param, Params, Port, TypeDecl};
use crate::message::{Message, Payload};
use crate::{Error, Operator};

/// The handle an operator sends through; valid during one call.
pub struct Emitter<'call> {
    raw: *mut abi::FlowEmitter,
    _call: PhantomData<&'call mut abi::FlowEmitter>,
}

impl<'call> Emitter<'call> {
    /// Sends `payload` on output `port`, stamped like the message being processed.
    pub fn send(&mut self, port: usize, payload: &Payload<'_>) -> Result<(), Error> {
        let mut strings = Vec::new();
        let message = payload.to_abi(&mut strings);
        // SAFETY: the host's emitter is valid for this call; the message and
        // its strings live until emit returns, and the host copies or adopts it.
        let status = unsafe { ((*self.raw).emit)((*self.raw).context, port as u32, &message) };
        if status == abi::status::OK {
            Ok(())
        } else {
            Err(format!("flow refused a message sent on output {port}").into())
        }
    }

    /// A zeroed host buffer of `len` bytes: fill it, wrap it in an
    /// [`crate::Image`] and send it, and the pixels travel without a copy.
    /// It is freed when no message needs it any more.
    pub fn alloc(&mut self, len: usize) -> Result<&'call mut [u8], Error> {
        // SAFETY: the host's emitter is valid for this call.
        let buffer = unsafe { ((*self.raw).alloc)((*self.raw).context, len as u64) };
        if buffer.data.is_null() {
            return Err(format!("flow could not lend a buffer of {len} bytes").into());
        }
        // SAFETY: the host lends `len` writable bytes, alive past this call
        // only through messages that reference them.
        Ok(unsafe { std::slice::from_raw_parts_mut(buffer.data, buffer.len as usize) })
    }
}

/// Writes `text` into the host's error slot, truncated on a character boundary.
///
/// # Safety
/// `error` must be null or point to a writable [`abi::FlowError`].
unsafe fn report(error: *mut abi::FlowError, text: &str) {
    // SAFETY: the caller passes null or a writable error.
    let Some(error) = (unsafe { error.as_mut() }) else { return };
    let mut end = text.len().min(error.message.len() - 1);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    for (slot, byte) in error.message.iter_mut().zip(text[..end].bytes()) {
        *slot = byte as c_char;
    }
    error.message[end] = 0;
}

fn panic_text(panic: Box<dyn std::any::Any + Send>) -> String {
    let message = panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into());
    format!("panicked: {message}")
}

/// Runs `f`, turning an error or a panic into a status and a message.
///
/// # Safety
/// `error` as for [`report`].
unsafe fn guarded(error: *mut abi::FlowError, f: impl FnOnce() -> Result<(), Error>) -> i32 {
    let text = match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => return abi::status::OK,
        Ok(Err(err)) => err.to_string(),
        Err(panic) => panic_text(panic),
    };
    // SAFETY: the caller passes null or a writable error.
    unsafe { report(error, &text) };
    abi::status::ERROR
}

unsafe extern "C" fn create<O: Operator>(
    params: *const abi::FlowParam,
    count: u32,
    error: *mut abi::FlowError,
) -> *mut c_void {
    let mut made = None;
    // SAFETY: the host passes `count` valid parameters and a writable error.
    let status = unsafe {
        guarded(error, || {
            let params = Params::from_raw(params, count, &O::params());
            made = Some(O::new(&params)?);
            Ok(())
        })
    };
    match made {
        Some(op) if status == abi::status::OK => Box::into_raw(Box::new(op)).cast(),
        _ => std::ptr::null_mut(),
    }
}

unsafe extern "C" fn process<O: Operator>(
    state: *mut c_void,
    input: u32,
    message: *const abi::FlowMessage,
    emitter: *mut abi::FlowEmitter,
    error: *mut abi::FlowError,
) -> i32 {
    // SAFETY: `state` came from `create::<O>`; the host passes a valid
    // message and emitter for the call.
    unsafe {
        guarded(error, || {
            let op = &mut *state.cast::<O>();
            let message = Message::from_abi(message.as_ref().ok_or("null message")?)?;
            op.process(input as usize, &message, &mut Emitter { raw: emitter, _call: PhantomData })
        })
    }
}

unsafe extern "C" fn finish<O: Operator>(
    state: *mut c_void,
    emitter: *mut abi::FlowEmitter,
    error: *mut abi::FlowError,
) -> i32 {
    // SAFETY: as for `process`.
    unsafe { guarded(error, || (*state.cast::<O>()).finish(&mut Emitter { raw: emitter, _call: PhantomData })) }
}

unsafe extern "C" fn destroy<O: Operator>(state: *mut c_void) {
    // SAFETY: `state` came from `create::<O>` and is destroyed once. A panic
    // in a destructor has nowhere to go; it must not unwind into C.
    let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(state.cast::<O>()) })));
}

/// Makes a NUL-terminated copy that lives as long as the library.
fn leak(text: &str) -> *const c_char {
    CString::new(text.replace('\0', "")).expect("NULs removed").into_raw()
}

fn leak_slice<T>(items: Vec<T>) -> *const T {
    if items.is_empty() { std::ptr::null() } else { Box::leak(items.into_boxed_slice()).as_ptr() }
}

fn port_decls(ports: &[Port]) -> (*const abi::FlowPortDecl, u32) {
    let decls: Vec<abi::FlowPortDecl> = ports
        .iter()
        .map(|p| {
            let (code, type_name) = p.ty.code();
            abi::FlowPortDecl {
                name: leak(p.name),
                port_type: code,
                required: p.required as u32,
                same_as: p.same_as.map_or(std::ptr::null(), leak),
                doc: leak(p.doc),
                type_name: type_name.map_or(std::ptr::null(), leak),
            }
        })
        .collect();
    (leak_slice(decls), ports.len() as u32)
}

fn param_decl(p: &Param) -> abi::FlowParamDecl {
    let mut value = abi::FlowParamValue { boolean: 0, integer: 0, number: 0.0, string: std::ptr::null() };
    let ty = match p.default {
        Default::Bool(b) => {
            value.boolean = b as u32;
            abi::param_type::BOOL
        }
        Default::Integer(i) => {
            value.integer = i;
            abi::param_type::INTEGER
        }
        Default::Number(n) => {
            value.number = n;
            abi::param_type::NUMBER
        }
        Default::Text(s) => {
            value.string = leak(s);
            abi::param_type::STRING
        }
    };
    abi::FlowParamDecl {
        name: leak(p.name),
        param_type: ty,
        required: p.required as u32,
        default_value: value,
        has_minimum: p.range.0.is_some() as u32,
        has_maximum: p.range.1.is_some() as u32,
        minimum: p.range.0.unwrap_or(0.0),
        maximum: p.range.1.unwrap_or(0.0),
        doc: leak(p.doc),
    }
}

/// The ABI declaration of operator `O` (its strings live as long as the library).
pub fn operator_decl<O: Operator>() -> abi::FlowOperatorDecl {
    let (inputs, input_count) = port_decls(&O::inputs());
    let (outputs, output_count) = port_decls(&O::outputs());
    let params: Vec<abi::FlowParamDecl> = O::params().iter().map(param_decl).collect();
    abi::FlowOperatorDecl {
        name: leak(O::NAME),
        doc: leak(O::DOC),
        kind: O::KIND as u32,
        input_count,
        inputs,
        output_count,
        param_count: params.len() as u32,
        outputs,
        params: leak_slice(params),
        create: Some(create::<O>),
        process: Some(process::<O>),
        finish: Some(finish::<O>),
        destroy: Some(destroy::<O>),
    }
}

/// A plugin's declaration, made once by [`crate::export_plugin!`].
pub struct PluginDecl {
    decl: abi::FlowPluginDecl,
}

// SAFETY: immutable after construction, and its pointers are to leaked,
// never-freed data, so any thread may read it.
unsafe impl Send for PluginDecl {}
// SAFETY: as for Send.
unsafe impl Sync for PluginDecl {}

fn type_decl(t: &TypeDecl) -> abi::FlowTypeDecl {
    abi::FlowTypeDecl {
        name: leak(t.name),
        schema_name: leak(t.schema_name),
        schema_encoding: leak(t.schema_encoding),
        schema: t.schema.as_ptr(),
        schema_len: t.schema.len() as u64,
        message_encoding: leak(t.message_encoding),
        topic: leak(t.topic),
    }
}

impl PluginDecl {
    /// Declares a plugin called `name` with `operators` and the message `types` they use.
    pub fn new(name: &str, operators: Vec<abi::FlowOperatorDecl>, types: &[TypeDecl]) -> Self {
        let operator_count = operators.len() as u32;
        let types: Vec<abi::FlowTypeDecl> = types.iter().map(type_decl).collect();
        Self {
            decl: abi::FlowPluginDecl {
                name: leak(name),
                operator_count,
                type_count: types.len() as u32,
                operators: leak_slice(operators),
                types: leak_slice(types),
            },
        }
    }

    /// The pointer `flow_plugin_declare` returns.
    pub fn as_ptr(&self) -> *const abi::FlowPluginDecl {
        &self.decl
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PortType;

    struct Panicky;

    impl Operator for Panicky {
        const NAME: &'static str = "test.panicky";
        const DOC: &'static str = "Panics on its second message.";

        fn inputs() -> Vec<Port> {
            vec![Port::new("in", PortType::Scalar, "")]
        }

        fn params() -> Vec<Param> {
            vec![Param::integer("limit", 1, "")]
        }

        fn new(params: &Params) -> Result<Self, Error> {
            if params.integer("limit")? < 0 {
                return Err("limit must not be negative".into());
            }
            Ok(Panicky)
        }

        fn process(&mut self, _: usize, msg: &Message<'_>, _: &mut Emitter<'_>) -> Result<(), Error> {
            match msg.payload {
                Payload::Scalar(v) if v > 1.0 => panic!("too big: {v}"),
                _ => Ok(()),
            }
        }
    }

    fn message(value: f64) -> abi::FlowMessage {
        Payload::Scalar(value).to_abi(&mut Vec::new())
    }

    fn error_text(error: &abi::FlowError) -> String {
        let bytes: Vec<u8> = error.message.iter().take_while(|c| **c != 0).map(|c| *c as u8).collect();
        String::from_utf8(bytes).unwrap()
    }

    #[test]
    fn a_panic_becomes_an_error_status_with_its_message() {
        let decl = operator_decl::<Panicky>();
        let name = CString::new("limit").unwrap();
        let params = [abi::FlowParam {
            name: name.as_ptr(),
            value: abi::FlowParamValue { boolean: 0, integer: 1, number: 0.0, string: std::ptr::null() },
        }];
        let mut error = abi::FlowError { message: [0; 512] };
        // SAFETY: the arguments are what the host passes, alive for the call.
        let state = unsafe { (decl.create.unwrap())(params.as_ptr(), 1, &mut error) };
        assert!(!state.is_null());
        let mut emitter = abi::FlowEmitter { context: std::ptr::null_mut(), emit: refuse, alloc: no_alloc };
        // SAFETY: as above.
        let first = unsafe { (decl.process.unwrap())(state, 0, &message(1.0), &mut emitter, &mut error) };
        assert_eq!(first, abi::status::OK);
        // SAFETY: as above.
        let second = unsafe { (decl.process.unwrap())(state, 0, &message(2.0), &mut emitter, &mut error) };
        assert_eq!(second, abi::status::ERROR);
        assert_eq!(error_text(&error), "panicked: too big: 2");
        // SAFETY: `state` came from `create` and is destroyed once.
        unsafe { (decl.destroy.unwrap())(state) };
    }

    #[test]
    fn a_refused_parameter_is_reported_and_creates_nothing() {
        let decl = operator_decl::<Panicky>();
        let name = CString::new("limit").unwrap();
        let params = [abi::FlowParam {
            name: name.as_ptr(),
            value: abi::FlowParamValue { boolean: 0, integer: -1, number: 0.0, string: std::ptr::null() },
        }];
        let mut error = abi::FlowError { message: [0; 512] };
        // SAFETY: the arguments are what the host passes, alive for the call.
        let state = unsafe { (decl.create.unwrap())(params.as_ptr(), 1, &mut error) };
        assert!(state.is_null());
        assert_eq!(error_text(&error), "limit must not be negative");
    }

    #[test]
    fn long_errors_are_truncated_on_a_character_boundary() {
        let mut error = abi::FlowError { message: [0; 512] };
        // SAFETY: a writable error.
        unsafe { report(&mut error, &"é".repeat(600)) };
        let text = error_text(&error);
        assert_eq!(text.len(), 510);
        assert!(text.chars().all(|c| c == 'é'));
    }

    unsafe extern "C" fn refuse(_: *mut c_void, _: u32, _: *const abi::FlowMessage) -> i32 {
        abi::status::ERROR
    }

    unsafe extern "C" fn no_alloc(_: *mut c_void, _: u64) -> abi::FlowBuffer {
        abi::FlowBuffer { data: std::ptr::null_mut(), len: 0 }
    }
}
