/* Prints the verdict header's layout as `name offset size` lines, for tests/tests/clients.rs to compare with the
 * Rust definition; with a file argument, also decodes a raw header written by the Rust side. */
#include "failrag_verdict.h"
#include <stdio.h>
#include <string.h>

#define FIELD(f) printf(#f " %zu %zu\n", offsetof(failrag_verdict_header, f), sizeof(((failrag_verdict_header *)0)->f))

static void text(const char *name, const uint8_t *field, size_t size) {
    char buf[65] = {0};
    memcpy(buf, field, size < 64 ? size : 64);
    printf("%s=%s\n", name, buf);
}

int main(int argc, char **argv) {
    printf("size %zu %zu\n", sizeof(failrag_verdict_header), _Alignof(failrag_verdict_header));
    FIELD(layout_version); FIELD(revision); FIELD(window_id); FIELD(window_start_wall_ns); FIELD(window_end_wall_ns);
    FIELD(nearest_distance); FIELD(overall_status); FIELD(mode); FIELD(flags); FIELD(camera_id); FIELD(operation);
    FIELD(nearest_scenario);
    if (argc > 1) {
        failrag_verdict_header h;
        FILE *f = fopen(argv[1], "rb");
        if (!f || fread(&h, sizeof h, 1, f) != 1) { fprintf(stderr, "cannot read %s\n", argv[1]); return 1; }
        fclose(f);
        if (h.layout_version != FAILRAG_VERDICT_LAYOUT_VERSION) {
            fprintf(stderr, "verdict layout version %u, this client reads %u\n", h.layout_version, FAILRAG_VERDICT_LAYOUT_VERSION);
            return 2;
        }
        printf("window_id=%llu\nrevision=%u\nfinal=%u\nunmatched=%u\nstatus=%u\nmode=%u\ndistance=%.6f\n",
               (unsigned long long)h.window_id, h.revision, h.flags & FAILRAG_VERDICT_FLAG_FINAL,
               (h.flags & FAILRAG_VERDICT_FLAG_UNMATCHED) != 0, h.overall_status, h.mode, h.nearest_distance);
        text("camera", h.camera_id, sizeof h.camera_id);
        text("operation", h.operation, sizeof h.operation);
        text("nearest", h.nearest_scenario, sizeof h.nearest_scenario);
    }
    return 0;
}
