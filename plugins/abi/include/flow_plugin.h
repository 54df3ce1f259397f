/*
 * flow plugin ABI, version 1: the C view of the flow-plugin-abi crate
 * (plugins/abi/src/lib.rs). Every struct here matches its Rust twin field for
 * field; tests/plugins.rs compiles a probe against this header and compares
 * sizes and offsets.
 *
 * A plugin is a shared library exporting two functions:
 *
 *   uint32_t flow_plugin_abi_version(void);       // return FLOW_PLUGIN_ABI_VERSION
 *   const FlowPluginDecl *flow_plugin_declare(void);
 *
 * Ownership: what the host passes in is borrowed for the call. What a plugin
 * emits is copied or adopted before emit() returns; pixel data pointing into
 * an input message or into a buffer from alloc() is shared without a copy.
 * State made by create() is released by exactly one destroy().
 */
#ifndef FLOW_PLUGIN_H
#define FLOW_PLUGIN_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FLOW_PLUGIN_ABI_VERSION 2u

/* Port types. */
#define FLOW_PORT_STEREO 0u
#define FLOW_PORT_IMAGE 1u
#define FLOW_PORT_DISPARITY 2u
#define FLOW_PORT_POSE 3u
#define FLOW_PORT_ORIENTATION 4u
#define FLOW_PORT_ACCELERATION 5u
#define FLOW_PORT_GPS 6u
#define FLOW_PORT_POINTCLOUD 7u
#define FLOW_PORT_VERDICT 8u /* reserved: ABI v1's verdicts; since v2 a TYPED "verdict" */
#define FLOW_PORT_BYTES 9u
#define FLOW_PORT_SCALAR 10u
#define FLOW_PORT_ANY 11u
/* A declared type (flow's or a plugin's), named by type_name; its data are
   bytes in the type's message encoding (JSON for flow's own types). */
#define FLOW_PORT_TYPED 12u

/* Pixel formats. */
#define FLOW_PIXEL_GRAY8 0u
#define FLOW_PIXEL_GRAY16 1u
#define FLOW_PIXEL_RGB8 2u
#define FLOW_PIXEL_BGR8 3u
#define FLOW_PIXEL_RGBA8 4u
#define FLOW_PIXEL_BGRA8 5u
#define FLOW_PIXEL_YUYV 6u
#define FLOW_PIXEL_UYVY 7u
#define FLOW_PIXEL_BAYER_RGGB8 8u
#define FLOW_PIXEL_BAYER_BGGR8 9u
#define FLOW_PIXEL_BAYER_GBRG8 10u
#define FLOW_PIXEL_BAYER_GRBG8 11u

/* Operator kinds. */
#define FLOW_KIND_TRANSFORM 1u
#define FLOW_KIND_SINK 2u

/* Parameter types. */
#define FLOW_PARAM_BOOL 0u
#define FLOW_PARAM_INTEGER 1u
#define FLOW_PARAM_NUMBER 2u
#define FLOW_PARAM_STRING 3u

/* Clocks (a device's clock is FLOW_CLOCK_DEVICE + its index). */
#define FLOW_CLOCK_HOST 0u
#define FLOW_CLOCK_UNIX 1u
#define FLOW_CLOCK_DATASET 2u
#define FLOW_CLOCK_DEVICE 16u

/* Header flags: on an emitted message, use stamp_ns and clock as given;
 * without it (a zeroed header) the message is stamped like the input. */
#define FLOW_HEADER_EXPLICIT_STAMP 1u

/* Status codes. */
#define FLOW_OK 0
#define FLOW_ERROR 1

typedef struct FlowError {
    char message[512]; /* NUL-terminated UTF-8, written by the plugin on error */
} FlowError;

typedef struct FlowParamValue {
    uint32_t boolean;   /* FLOW_PARAM_BOOL: 0 or 1 */
    int64_t integer;    /* FLOW_PARAM_INTEGER */
    double number;      /* FLOW_PARAM_NUMBER */
    const char *string; /* FLOW_PARAM_STRING, or NULL */
} FlowParamValue;

typedef struct FlowPortDecl {
    const char *name;
    uint32_t port_type;  /* FLOW_PORT_* */
    uint32_t required;   /* inputs: 1 if the graph must feed it */
    const char *same_as; /* outputs of type ANY: the input whose type it carries, or NULL */
    const char *doc;
    const char *type_name; /* FLOW_PORT_TYPED: the type's name; else NULL */
} FlowPortDecl;

/* A message type the plugin declares. One name is one type: flow refuses a
   second declaration of a name with a different schema. */
typedef struct FlowTypeDecl {
    const char *name;             /* as ports name it */
    const char *schema_name;      /* in recordings, e.g. "example.Brightness" */
    const char *schema_encoding;  /* MCAP's names: "jsonschema", "protobuf", ... */
    const uint8_t *schema;        /* schema_len bytes */
    uint64_t schema_len;
    const char *message_encoding; /* MCAP's names: "json", "protobuf", ... */
    const char *topic;            /* where mcap.record writes it; NULL: "/" + name */
} FlowTypeDecl;

typedef struct FlowParamDecl {
    const char *name;
    uint32_t param_type; /* FLOW_PARAM_* */
    uint32_t required;   /* 1: no default */
    FlowParamValue default_value;
    uint32_t has_minimum;
    uint32_t has_maximum;
    double minimum;
    double maximum;
    const char *doc;
} FlowParamDecl;

typedef struct FlowParam {
    const char *name;
    FlowParamValue value; /* defaults already filled in */
} FlowParam;

typedef struct FlowHeader {
    int64_t stamp_ns;
    uint32_t clock; /* FLOW_CLOCK_* */
    uint32_t flags; /* FLOW_HEADER_* */
    uint64_t seq;
} FlowHeader;

typedef struct FlowImage {
    uint32_t width;
    uint32_t height;
    uint64_t stride; /* bytes from one row to the next */
    uint32_t format; /* FLOW_PIXEL_* */
    uint32_t reserved;
    const uint8_t *data;
    uint64_t len;
} FlowImage;

typedef struct FlowStereoGeometry {
    double focal_px;
    double cu; /* principal point, px */
    double cv;
    double baseline_m;
} FlowStereoGeometry;

typedef struct FlowStereo {
    FlowImage left;
    FlowImage right;
    uint32_t has_skew;
    uint32_t has_geometry; /* 1 for rectified pairs */
    int64_t skew_ns; /* right capture time minus left */
    FlowStereoGeometry geometry;
} FlowStereo;

typedef struct FlowDisparity {
    FlowImage map; /* 16-bit fixed point, 4 fractional bits */
    float density; /* percent */
    uint32_t has_left;
    FlowImage left;
} FlowDisparity;

typedef struct FlowPose {
    double translation[3];
    double rotation[4]; /* w, x, y, z */
    const char *frame;
} FlowPose;

typedef struct FlowOrientation {
    double rotation[4]; /* w, x, y, z */
    uint32_t has_accuracy;
    uint32_t reserved;
    double accuracy_rad;
} FlowOrientation;

typedef struct FlowGps {
    double latitude_deg;
    double longitude_deg;
    double altitude_m;  /* NaN if unknown, likewise below */
    double accuracy_m;
    double speed_mps;
    double bearing_deg;
} FlowGps;

typedef struct FlowPointCloud {
    const float *points;   /* x, y, z per point */
    const uint8_t *colors; /* r, g, b per point */
    uint64_t count;
} FlowPointCloud;

typedef struct FlowBytes {
    const char *schema;
    const uint8_t *data;
    uint64_t len;
} FlowBytes;

typedef struct FlowTyped {
    const char *type_name;
    const uint8_t *data;
    uint64_t len;
} FlowTyped;

typedef union FlowPayload {
    FlowStereo stereo;
    FlowImage image;
    FlowDisparity disparity;
    FlowPose pose;
    FlowOrientation orientation;
    double acceleration[3];
    FlowGps gps;
    FlowPointCloud pointcloud;
    FlowBytes bytes;
    double scalar;
    FlowTyped typed;
} FlowPayload;

typedef struct FlowMessage {
    FlowHeader header;
    uint32_t payload_type; /* FLOW_PORT_*, never ANY */
    uint32_t reserved;
    FlowPayload payload;
} FlowMessage;

typedef struct FlowBuffer {
    uint8_t *data; /* NULL if allocation failed */
    uint64_t len;
} FlowBuffer;

typedef struct FlowEmitter {
    void *context;
    int32_t (*emit)(void *context, uint32_t port, const FlowMessage *message);
    FlowBuffer (*alloc)(void *context, uint64_t len);
} FlowEmitter;

typedef struct FlowOperatorDecl {
    const char *name;
    const char *doc;
    uint32_t kind; /* FLOW_KIND_* */
    uint32_t input_count;
    const FlowPortDecl *inputs;
    uint32_t output_count;
    uint32_t param_count;
    const FlowPortDecl *outputs;
    const FlowParamDecl *params;
    void *(*create)(const FlowParam *params, uint32_t count, FlowError *error); /* never NULL */
    int32_t (*process)(void *state, uint32_t input, const FlowMessage *message, FlowEmitter *emitter,
                       FlowError *error); /* never NULL */
    int32_t (*finish)(void *state, FlowEmitter *emitter, FlowError *error); /* may be NULL */
    void (*destroy)(void *state); /* never NULL */
} FlowOperatorDecl;

typedef struct FlowPluginDecl {
    const char *name;
    uint32_t operator_count;
    uint32_t type_count;
    const FlowOperatorDecl *operators;
    const FlowTypeDecl *types; /* may be NULL when type_count is 0 */
} FlowPluginDecl;

#ifdef __cplusplus
}
#endif

#endif /* FLOW_PLUGIN_H */
