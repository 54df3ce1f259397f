/* Test fixture: a plugin built for a future ABI. Its declaration must never be read. */
#include <stdint.h>
#include <stdlib.h>
uint32_t flow_plugin_abi_version(void) { return 999; }
const void *flow_plugin_declare(void) { abort(); }
