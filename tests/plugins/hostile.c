/* Test fixture: declarations a host must refuse, and an allocation it must
 * refuse, without crashing. FLOW_HOSTILE picks which declaration
 * flow_plugin_declare returns. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "flow_plugin.h"

static const FlowPortDecl ANY_IN[] = {{"in", FLOW_PORT_ANY, 1, NULL, "anything", NULL}};
static const FlowPortDecl ANY_OUT[] = {{"out", FLOW_PORT_ANY, 1, "in", "the same", NULL}};
static const FlowPortDecl TWO_INS[] = {{"in", FLOW_PORT_ANY, 1, NULL, "", NULL}, {"in", FLOW_PORT_ANY, 1, NULL, "", NULL}};

static void *make(const FlowParam *params, uint32_t count, FlowError *error) {
    (void)params;
    (void)count;
    (void)error;
    return malloc(16);
}

static void destroy(void *state) { free(state); }

static int32_t forward(void *state, uint32_t input, const FlowMessage *message, FlowEmitter *emitter,
                       FlowError *error) {
    (void)state;
    (void)input;
    (void)error;
    return emitter->emit(emitter->context, 0, message);
}

/* Asks for 2^62 bytes: the header promises NULL, so this reports an error. */
static int32_t greedy(void *state, uint32_t input, const FlowMessage *message, FlowEmitter *emitter,
                      FlowError *error) {
    (void)state;
    (void)input;
    (void)message;
    FlowBuffer buffer = emitter->alloc(emitter->context, (uint64_t)1 << 62);
    if (buffer.data == NULL) {
        snprintf(error->message, sizeof error->message, "alloc of 2^62 bytes returned NULL");
        return FLOW_ERROR;
    }
    return FLOW_OK;
}

#define OP(name, inputs, input_count, process, create, destroy_fn)                                             \
    {name, "", FLOW_KIND_TRANSFORM, input_count, inputs, 1, 0, ANY_OUT, NULL, create, process, NULL, destroy_fn}

static const FlowOperatorDecl NULL_CREATE[] = {OP("hostile.op", ANY_IN, 1, forward, NULL, destroy)};
static const FlowOperatorDecl NULL_PROCESS[] = {OP("hostile.op", ANY_IN, 1, NULL, make, destroy)};
static const FlowOperatorDecl NULL_DESTROY[] = {OP("hostile.op", ANY_IN, 1, forward, make, NULL)};
static const FlowOperatorDecl HUGE_COUNT[] = {OP("hostile.op", ANY_IN, 1000000000u, forward, make, destroy)};
static const FlowOperatorDecl EMPTY_NAME[] = {OP("", ANY_IN, 1, forward, make, destroy)};
static const FlowOperatorDecl TWINS[] = {OP("hostile.op", ANY_IN, 1, forward, make, destroy),
                                         OP("hostile.op", ANY_IN, 1, forward, make, destroy)};
static const FlowOperatorDecl SAME_PORTS[] = {OP("hostile.op", TWO_INS, 2, forward, make, destroy)};
static const FlowOperatorDecl GREEDY[] = {OP("hostile.greedy", ANY_IN, 1, greedy, make, destroy)};

#define COUNT(a) (uint32_t)(sizeof a / sizeof a[0])

const FlowPluginDecl *flow_plugin_declare(void) {
    static FlowPluginDecl plugin = {"hostile", 0, 0, NULL, NULL};
    const char *which = getenv("FLOW_HOSTILE");
    which = which ? which : "";
    const FlowOperatorDecl *ops = GREEDY;
    uint32_t count = COUNT(GREEDY);
    if (strcmp(which, "null_create") == 0) ops = NULL_CREATE, count = COUNT(NULL_CREATE);
    if (strcmp(which, "null_process") == 0) ops = NULL_PROCESS, count = COUNT(NULL_PROCESS);
    if (strcmp(which, "null_destroy") == 0) ops = NULL_DESTROY, count = COUNT(NULL_DESTROY);
    if (strcmp(which, "huge_count") == 0) ops = HUGE_COUNT, count = COUNT(HUGE_COUNT);
    if (strcmp(which, "empty_name") == 0) ops = EMPTY_NAME, count = COUNT(EMPTY_NAME);
    if (strcmp(which, "twins") == 0) ops = TWINS, count = COUNT(TWINS);
    if (strcmp(which, "same_ports") == 0) ops = SAME_PORTS, count = COUNT(SAME_PORTS);
    if (strcmp(which, "huge_operator_count") == 0) ops = GREEDY, count = 2000000000u;
    plugin.operators = ops;
    plugin.operator_count = count;
    return &plugin;
}

uint32_t flow_plugin_abi_version(void) { return FLOW_PLUGIN_ABI_VERSION; }
