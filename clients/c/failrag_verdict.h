/* Fail-RAG verdict header: the fixed part of every sample on the iceoryx2 service `failrag/<camera>/verdicts`.
 *
 * Byte for byte the Rust `failrag_ipc::VerdictHeader` (ipc/src/verdict.rs), layout version 1; the payload after it
 * is the verdict's UTF-8 JSON body (docs/verdict-contract.md, docs/verdict.schema.json). iceoryx2 checks the header's
 * type name, size and alignment when a client opens the service: use FAILRAG_VERDICT_HEADER_TYPE_NAME.
 * tests/tests/clients.rs compiles layout_check.c against this header and compares every offset with Rust's.
 */
#ifndef FAILRAG_VERDICT_H
#define FAILRAG_VERDICT_H

#include <stddef.h>
#include <stdint.h>

#define FAILRAG_VERDICT_LAYOUT_VERSION 1u
#define FAILRAG_VERDICT_SCHEMA_VERSION 1u
#define FAILRAG_VERDICT_HEADER_TYPE_NAME "failrag::VerdictHeader/v1"
#define FAILRAG_VERDICT_FLAG_FINAL 1u
/* Nothing in memory matched the window (beyond the camera's open-set threshold): every object unknown. */
#define FAILRAG_VERDICT_FLAG_UNMATCHED 2u
#define FAILRAG_EVENT_VERDICT 2u

enum failrag_status { FAILRAG_STATUS_NORMAL = 0, FAILRAG_STATUS_ANOMALOUS = 1, FAILRAG_STATUS_UNKNOWN = 2 };
enum failrag_mode { FAILRAG_MODE_RETRIEVAL_ONLY = 0, FAILRAG_MODE_VLM = 1 };

/* Little-endian (the host's), naturally aligned, no padding. Text fields are UTF-8, NUL-padded, and NOT
 * NUL-terminated when full: copy at most the field's size. */
typedef struct failrag_verdict_header {
    uint32_t layout_version;       /* FAILRAG_VERDICT_LAYOUT_VERSION; refuse anything else */
    uint32_t revision;             /* 1 = retrieval-only, 2 = VLM stage */
    uint64_t window_id;            /* per agent process and camera, increasing */
    uint64_t window_start_wall_ns; /* capture time of the first and last frame, ns since the Unix epoch */
    uint64_t window_end_wall_ns;
    float nearest_distance;        /* under the camera's metric; NaN when nothing was retrieved */
    uint32_t overall_status;       /* enum failrag_status */
    uint32_t mode;                 /* enum failrag_mode */
    uint32_t flags;                /* FAILRAG_VERDICT_FLAG_*; ignore unknown bits */
    uint8_t camera_id[32];
    uint8_t operation[32];
    uint8_t nearest_scenario[64];
} failrag_verdict_header;

_Static_assert(sizeof(failrag_verdict_header) == 176, "verdict header size");
_Static_assert(_Alignof(failrag_verdict_header) == 8, "verdict header alignment");
_Static_assert(offsetof(failrag_verdict_header, layout_version) == 0, "layout_version");
_Static_assert(offsetof(failrag_verdict_header, revision) == 4, "revision");
_Static_assert(offsetof(failrag_verdict_header, window_id) == 8, "window_id");
_Static_assert(offsetof(failrag_verdict_header, window_start_wall_ns) == 16, "window_start_wall_ns");
_Static_assert(offsetof(failrag_verdict_header, window_end_wall_ns) == 24, "window_end_wall_ns");
_Static_assert(offsetof(failrag_verdict_header, nearest_distance) == 32, "nearest_distance");
_Static_assert(offsetof(failrag_verdict_header, overall_status) == 36, "overall_status");
_Static_assert(offsetof(failrag_verdict_header, mode) == 40, "mode");
_Static_assert(offsetof(failrag_verdict_header, flags) == 44, "flags");
_Static_assert(offsetof(failrag_verdict_header, camera_id) == 48, "camera_id");
_Static_assert(offsetof(failrag_verdict_header, operation) == 80, "operation");
_Static_assert(offsetof(failrag_verdict_header, nearest_scenario) == 112, "nearest_scenario");

#endif
