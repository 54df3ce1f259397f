/*
 * An example flow plugin in C: `c.invert` inverts both images of a gray stereo
 * pair (255 - v). Output pixels go into buffers lent by flow (emitter->alloc),
 * so they travel on without a copy.
 *
 * Build: cc -shared -fPIC -O2 -I../../abi/include invert.c -o libflow_c_invert.so
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "flow_plugin.h"

typedef struct {
    uint64_t frames;
} InvertState;

static const FlowPortDecl INPUTS[] = {
    {"stereo", FLOW_PORT_STEREO, 1, NULL, "Gray 8-bit stereo pairs"},
};
static const FlowPortDecl OUTPUTS[] = {
    {"stereo", FLOW_PORT_STEREO, 1, NULL, "The pairs, inverted"},
};

static void fail(FlowError *error, const char *message) {
    snprintf(error->message, sizeof error->message, "%s", message);
}

static void *invert_create(const FlowParam *params, uint32_t count, FlowError *error) {
    (void)params;
    (void)count;
    InvertState *state = calloc(1, sizeof *state);
    if (state == NULL) fail(error, "out of memory");
    return state;
}

/* Writes the inverse of `in` into a buffer lent by flow and describes it in `out`. */
static int invert_image(const FlowImage *in, FlowImage *out, FlowEmitter *emitter, FlowError *error) {
    if (in->format != FLOW_PIXEL_GRAY8) {
        fail(error, "c.invert takes gray 8-bit images");
        return FLOW_ERROR;
    }
    uint64_t size = (uint64_t)in->width * in->height;
    FlowBuffer buffer = emitter->alloc(emitter->context, size);
    if (buffer.data == NULL) {
        fail(error, "flow could not lend an output buffer");
        return FLOW_ERROR;
    }
    for (uint32_t y = 0; y < in->height; y++) {
        const uint8_t *src = in->data + (uint64_t)y * in->stride;
        uint8_t *dst = buffer.data + (uint64_t)y * in->width;
        for (uint32_t x = 0; x < in->width; x++) dst[x] = (uint8_t)(255 - src[x]);
    }
    *out = *in;
    out->stride = in->width;
    out->data = buffer.data;
    out->len = size;
    return FLOW_OK;
}

static int32_t invert_process(void *state, uint32_t input, const FlowMessage *message, FlowEmitter *emitter,
                              FlowError *error) {
    (void)input;
    if (message->payload_type != FLOW_PORT_STEREO) {
        fail(error, "c.invert takes stereo pairs");
        return FLOW_ERROR;
    }
    FlowMessage out;
    memset(&out, 0, sizeof out); /* a zeroed header: stamped like the input */
    out.payload_type = FLOW_PORT_STEREO;
    out.payload.stereo = message->payload.stereo;
    if (invert_image(&message->payload.stereo.left, &out.payload.stereo.left, emitter, error) != FLOW_OK ||
        invert_image(&message->payload.stereo.right, &out.payload.stereo.right, emitter, error) != FLOW_OK) {
        return FLOW_ERROR;
    }
    ((InvertState *)state)->frames++;
    if (emitter->emit(emitter->context, 0, &out) != FLOW_OK) {
        fail(error, "flow refused the inverted pair");
        return FLOW_ERROR;
    }
    return FLOW_OK;
}

static void invert_destroy(void *state) { free(state); }

static const FlowOperatorDecl OPERATORS[] = {{
    .name = "c.invert",
    .doc = "Inverts both images of a gray stereo pair (plugin example in C).",
    .kind = FLOW_KIND_TRANSFORM,
    .input_count = 1,
    .inputs = INPUTS,
    .output_count = 1,
    .param_count = 0,
    .outputs = OUTPUTS,
    .params = NULL,
    .create = invert_create,
    .process = invert_process,
    .finish = NULL,
    .destroy = invert_destroy,
}};

static const FlowPluginDecl PLUGIN = {"c-invert", 1, 0, OPERATORS};

uint32_t flow_plugin_abi_version(void) { return FLOW_PLUGIN_ABI_VERSION; }

const FlowPluginDecl *flow_plugin_declare(void) { return &PLUGIN; }
