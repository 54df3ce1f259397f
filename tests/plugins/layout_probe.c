/* Prints the size and field offsets of every ABI struct, for comparison with Rust. */
#include <stddef.h>
#include <stdio.h>

#include "flow_plugin.h"

#define SIZE(T) printf(#T " %zu\n", sizeof(T))
#define FIELD(T, f) printf(#T "." #f " %zu\n", offsetof(T, f))

int main(void) {
    SIZE(FlowError);
    SIZE(FlowParamValue); FIELD(FlowParamValue, integer); FIELD(FlowParamValue, number); FIELD(FlowParamValue, string);
    SIZE(FlowPortDecl); FIELD(FlowPortDecl, port_type); FIELD(FlowPortDecl, same_as); FIELD(FlowPortDecl, doc); FIELD(FlowPortDecl, type_name);
    SIZE(FlowTypeDecl); FIELD(FlowTypeDecl, schema_name); FIELD(FlowTypeDecl, schema); FIELD(FlowTypeDecl, schema_len); FIELD(FlowTypeDecl, message_encoding); FIELD(FlowTypeDecl, topic);
    SIZE(FlowParamDecl); FIELD(FlowParamDecl, default_value); FIELD(FlowParamDecl, has_minimum); FIELD(FlowParamDecl, minimum); FIELD(FlowParamDecl, doc);
    SIZE(FlowParam); FIELD(FlowParam, value);
    SIZE(FlowHeader); FIELD(FlowHeader, clock); FIELD(FlowHeader, flags); FIELD(FlowHeader, seq);
    SIZE(FlowImage); FIELD(FlowImage, stride); FIELD(FlowImage, format); FIELD(FlowImage, data); FIELD(FlowImage, len);
    SIZE(FlowStereo); FIELD(FlowStereo, right); FIELD(FlowStereo, has_skew); FIELD(FlowStereo, has_geometry); FIELD(FlowStereo, skew_ns); FIELD(FlowStereo, geometry);
    SIZE(FlowStereoGeometry); FIELD(FlowStereoGeometry, cu); FIELD(FlowStereoGeometry, cv); FIELD(FlowStereoGeometry, baseline_m);
    SIZE(FlowDisparity); FIELD(FlowDisparity, density); FIELD(FlowDisparity, has_left); FIELD(FlowDisparity, left);
    SIZE(FlowPose); FIELD(FlowPose, rotation); FIELD(FlowPose, frame);
    SIZE(FlowOrientation); FIELD(FlowOrientation, has_accuracy); FIELD(FlowOrientation, accuracy_rad);
    SIZE(FlowGps); FIELD(FlowGps, bearing_deg);
    SIZE(FlowPointCloud); FIELD(FlowPointCloud, colors); FIELD(FlowPointCloud, count);
    SIZE(FlowTyped); FIELD(FlowTyped, type_name); FIELD(FlowTyped, data); FIELD(FlowTyped, len);
    SIZE(FlowBytes); FIELD(FlowBytes, data); FIELD(FlowBytes, len);
    SIZE(FlowPayload);
    SIZE(FlowMessage); FIELD(FlowMessage, payload_type); FIELD(FlowMessage, payload);
    SIZE(FlowBuffer); FIELD(FlowBuffer, len);
    SIZE(FlowEmitter); FIELD(FlowEmitter, emit); FIELD(FlowEmitter, alloc);
    SIZE(FlowOperatorDecl); FIELD(FlowOperatorDecl, kind); FIELD(FlowOperatorDecl, input_count); FIELD(FlowOperatorDecl, inputs);
    FIELD(FlowOperatorDecl, output_count); FIELD(FlowOperatorDecl, param_count); FIELD(FlowOperatorDecl, outputs);
    FIELD(FlowOperatorDecl, params); FIELD(FlowOperatorDecl, create); FIELD(FlowOperatorDecl, process);
    FIELD(FlowOperatorDecl, finish); FIELD(FlowOperatorDecl, destroy);
    SIZE(FlowPluginDecl); FIELD(FlowPluginDecl, operator_count); FIELD(FlowPluginDecl, type_count); FIELD(FlowPluginDecl, operators); FIELD(FlowPluginDecl, types);
    return 0;
}
