/*
 * An example flow plugin in C:
 * - `c.invert` inverts both images of a gray stereo pair (255 - v). Output
 *   pixels go into buffers lent by flow (emitter->alloc), so they travel on
 *   without a copy.
 * - `c.brightness` measures the left image's mean and sends it as a message
 *   of a type this plugin declares, `example.brightness` (JSON). The Rust
 *   example plugin declares the same type and reads it; `mcap.record` records it.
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
    {"stereo", FLOW_PORT_STEREO, 1, NULL, "Gray 8-bit stereo pairs", NULL},
};
static const FlowPortDecl OUTPUTS[] = {
    {"stereo", FLOW_PORT_STEREO, 1, NULL, "The pairs, inverted", NULL},
};

static const FlowPortDecl BRIGHTNESS_OUT[] = {
    {"brightness", FLOW_PORT_TYPED, 1, NULL, "The left image's mean gray level", "example.brightness"},
};

/* The type's schema: every plugin that declares `example.brightness` declares these bytes. */
static const char BRIGHTNESS_SCHEMA[] =
    "{\"type\":\"object\",\"properties\":{\"frame\":{\"type\":\"integer\"},"
    "\"mean\":{\"type\":\"number\"}},\"required\":[\"frame\",\"mean\"]}";

static const FlowTypeDecl TYPES[] = {{
    .name = "example.brightness",
    .schema_name = "example.Brightness",
    .schema_encoding = "jsonschema",
    .schema = (const uint8_t *)BRIGHTNESS_SCHEMA,
    .schema_len = sizeof BRIGHTNESS_SCHEMA - 1,
    .message_encoding = "json",
    .topic = "/example/brightness",
}};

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

static int32_t brightness_process(void *state, uint32_t input, const FlowMessage *message, FlowEmitter *emitter,
                                  FlowError *error) {
    (void)state;
    (void)input;
    const FlowImage *left = &message->payload.stereo.left;
    if (message->payload_type != FLOW_PORT_STEREO || left->format != FLOW_PIXEL_GRAY8) {
        fail(error, "c.brightness takes gray 8-bit stereo pairs");
        return FLOW_ERROR;
    }
    uint64_t sum = 0;
    for (uint32_t y = 0; y < left->height; y++) {
        const uint8_t *row = left->data + (uint64_t)y * left->stride;
        for (uint32_t x = 0; x < left->width; x++) sum += row[x];
    }
    double count = (double)left->width * (double)left->height;
    char json[128];
    int len = snprintf(json, sizeof json, "{\"frame\":%llu,\"mean\":%.17g}", (unsigned long long)message->header.seq,
                       count > 0 ? (double)sum / count : 0.0);
    FlowMessage out;
    memset(&out, 0, sizeof out);
    out.payload_type = FLOW_PORT_TYPED;
    out.payload.typed.type_name = "example.brightness";
    out.payload.typed.data = (const uint8_t *)json; /* copied by flow before emit returns */
    out.payload.typed.len = (uint64_t)len;
    if (emitter->emit(emitter->context, 0, &out) != FLOW_OK) {
        fail(error, "flow refused the brightness message");
        return FLOW_ERROR;
    }
    return FLOW_OK;
}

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
}, {
    .name = "c.brightness",
    .doc = "Sends the left image's mean gray level as an example.brightness message (plugin example in C).",
    .kind = FLOW_KIND_TRANSFORM,
    .input_count = 1,
    .inputs = INPUTS,
    .output_count = 1,
    .param_count = 0,
    .outputs = BRIGHTNESS_OUT,
    .params = NULL,
    .create = invert_create,
    .process = brightness_process,
    .finish = NULL,
    .destroy = invert_destroy,
}};

static const FlowPluginDecl PLUGIN = {"c-invert", 2, 1, OPERATORS, TYPES};

uint32_t flow_plugin_abi_version(void) { return FLOW_PLUGIN_ABI_VERSION; }

const FlowPluginDecl *flow_plugin_declare(void) { return &PLUGIN; }
