/* Test fixture: a C plugin whose operators fail in the ways a host must survive. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "flow_plugin.h"

static const FlowPortDecl ANY_IN[] = {{"in", FLOW_PORT_ANY, 1, NULL, "anything", NULL}};
static const FlowPortDecl ANY_OUT[] = {{"out", FLOW_PORT_ANY, 1, "in", "the same", NULL}};
static const FlowPortDecl IMAGE_OUT[] = {{"out", FLOW_PORT_IMAGE, 1, NULL, "an image", NULL}};
static const FlowParamDecl REFUSE_PARAMS[] = {
    {"refuse", FLOW_PARAM_BOOL, 0, {0, 0, 0.0, NULL}, 0, 0, 0.0, 0.0, "fail in create"},
};

static int counter;

static void *make(const FlowParam *params, uint32_t count, FlowError *error) {
    for (uint32_t i = 0; i < count; i++) {
        if (strcmp(params[i].name, "refuse") == 0 && params[i].value.boolean) {
            snprintf(error->message, sizeof error->message, "refusing to start, as asked");
            return NULL;
        }
    }
    return malloc(16);
}

static void destroy(void *state) { free(state); }

static int32_t fail_third(void *state, uint32_t input, const FlowMessage *message, FlowEmitter *emitter,
                          FlowError *error) {
    (void)state;
    (void)input;
    if (++counter % 3 == 0) {
        snprintf(error->message, sizeof error->message, "bad frame %d", counter);
        return FLOW_ERROR;
    }
    return emitter->emit(emitter->context, 0, message);
}

static int32_t bad_emit(void *state, uint32_t input, const FlowMessage *message, FlowEmitter *emitter,
                        FlowError *error) {
    (void)state;
    (void)input;
    (void)message;
    (void)error;
    static uint8_t pixels[10];
    FlowMessage out;
    memset(&out, 0, sizeof out);
    out.payload_type = FLOW_PORT_IMAGE;
    out.payload.image.width = 100; /* claims 100x100 gray pixels in a 10-byte buffer */
    out.payload.image.height = 100;
    out.payload.image.stride = 100;
    out.payload.image.format = FLOW_PIXEL_GRAY8;
    out.payload.image.data = pixels;
    out.payload.image.len = sizeof pixels;
    return emitter->emit(emitter->context, 0, &out);
}

static const FlowOperatorDecl OPERATORS[] = {
    {"test.refuse", "Fails to start when refuse = true.", FLOW_KIND_TRANSFORM, 1, ANY_IN, 1, 1, ANY_OUT,
     REFUSE_PARAMS, make, fail_third, NULL, destroy},
    {"test.third", "Fails on every third message.", FLOW_KIND_TRANSFORM, 1, ANY_IN, 1, 0, ANY_OUT, NULL, make,
     fail_third, NULL, destroy},
    {"test.bad_emit", "Emits an image larger than its buffer.", FLOW_KIND_TRANSFORM, 1, ANY_IN, 1, 0, IMAGE_OUT,
     NULL, make, bad_emit, NULL, destroy},
};

static const FlowPluginDecl PLUGIN = {"misbehave", 3, 0, OPERATORS, NULL};

uint32_t flow_plugin_abi_version(void) { return FLOW_PLUGIN_ABI_VERSION; }
const FlowPluginDecl *flow_plugin_declare(void) { return &PLUGIN; }
