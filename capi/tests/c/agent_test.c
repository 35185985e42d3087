/* End-to-end test of the fastslow C ABI, built and run by capi/tests/c_program.rs.
 *
 *     agent_test CHECKPOINT_DIR
 *
 * Loads the checkpoint on the CPU, drives agents through include/fastslow.h
 * only, checks every error path it can reach from C, and prints one `tick`
 * line per tick of the main agent (the Rust side replays the same inputs
 * in-process and compares). The last line is "N passed, M failed"; the exit
 * status is 0 only when nothing failed. */
#include "fastslow.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int passed = 0, failed = 0;

#define CHECK(cond, ...)                                      \
    do {                                                      \
        if (cond) {                                           \
            passed++;                                         \
        } else {                                              \
            failed++;                                         \
            fprintf(stderr, "FAIL %s:%d: %s: ", __FILE__, __LINE__, #cond); \
            fprintf(stderr, __VA_ARGS__);                     \
            fprintf(stderr, " (last error: %s)\n", fastslow_last_error()); \
        }                                                     \
    } while (0)

/* The frame of tick t: exact in binary (an integer ratio), so that the Rust
 * side rebuilds the same floats. */
static void make_frame(float *frame, size_t n, unsigned t) {
    for (size_t i = 0; i < n; i++) {
        frame[i] = (float)((i * 7u + t * 13u) % 101u) / 101.0f - 0.5f;
    }
}

static int contains(const char *haystack, const char *needle) {
    return strstr(haystack, needle) != NULL;
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s CHECKPOINT_DIR\n", argv[0]);
        return 2;
    }
    const char *dir = argv[1];
    CHECK(fastslow_abi_version() == FASTSLOW_ABI_VERSION, "abi %u", fastslow_abi_version());

    /* Load failures name the problem. */
    FastslowModel *model = NULL;
    FastslowStatus s = fastslow_model_load("/nonexistent/checkpoint", "cpu", &model);
    CHECK(s == FASTSLOW_ERR_LOAD && model == NULL, "status %d", s);
    CHECK(contains(fastslow_last_error(), "/nonexistent/checkpoint"), "message names the path");
    s = fastslow_model_load(dir, "tpu", &model);
    CHECK(s == FASTSLOW_ERR_INPUT, "status %d", s);
    CHECK(contains(fastslow_last_error(), "unknown backend `tpu`"), "message names the backend");
    s = fastslow_model_load(NULL, NULL, &model);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "`path` is NULL"), "NULL path");

    s = fastslow_model_load(dir, NULL, &model);
    CHECK(s == FASTSLOW_OK && model != NULL, "load %s: %d", dir, s);
    if (model == NULL) {
        printf("%d passed, %d failed\n", passed, failed);
        return 1;
    }
    CHECK(strcmp(fastslow_last_error(), "") == 0, "a success clears the last error");

    FastslowModelInfo info;
    s = fastslow_model_info(model, &info);
    CHECK(s == FASTSLOW_OK, "info");
    CHECK(info.hidden_size == 128 && info.n_visual == 4 && info.frame_len == 512 &&
              info.n_waypoints == 5 && info.vocab_size == 512 && info.layers == 4,
          "tiny geometry: hidden %zu visual %zu frame %zu waypoints %zu vocab %zu layers %zu",
          info.hidden_size, info.n_visual, info.frame_len, info.n_waypoints, info.vocab_size,
          info.layers);

    FastslowAgentConfig cfg;
    CHECK(fastslow_agent_config_default(&cfg) == FASTSLOW_OK, "config default");
    CHECK(cfg.mode == FASTSLOW_MODE_FASTSLOW && cfg.execution == FASTSLOW_EXECUTION_ASYNC &&
              cfg.k == 4 && cfg.window_cap == 40 && cfg.keep_on_cap == 20 &&
              cfg.replay_period == 2 && cfg.deadline_ms == 50.0,
          "defaults: mode %u execution %u k %u cap %u keep %u", cfg.mode, cfg.execution, cfg.k,
          cfg.window_cap, cfg.keep_on_cap);
    /* The schedule checks below are exact in sync execution. */
    cfg.execution = FASTSLOW_EXECUTION_SYNC;

    FastslowAgentConfig bad = cfg;
    bad.mode = 7;
    FastslowAgent *agent = NULL;
    s = fastslow_agent_create(model, &bad, &agent);
    CHECK(s == FASTSLOW_ERR_INPUT && agent == NULL && contains(fastslow_last_error(), "unknown mode 7"),
          "bad mode: %d", s);
    bad = cfg;
    bad.execution = 9;
    s = fastslow_agent_create(model, &bad, &agent);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "unknown execution 9"),
          "bad execution: %d", s);
    bad = cfg;
    bad.k = 0;
    s = fastslow_agent_create(model, &bad, &agent);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "k and the replay period"),
          "k = 0: %d", s);

    s = fastslow_agent_create(model, &cfg, &agent);
    CHECK(s == FASTSLOW_OK && agent != NULL, "create: %d", s);

    float frame[512];
    float wp[10];
    FastslowTickInfo ti;
    FastslowEgo ego = {0};
    make_frame(frame, 512, 0);
    s = fastslow_agent_tick(agent, frame, 512, &ego, wp, 10, &ti);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "tick before set_instruction"),
          "tick before instruction: %d", s);

    const uint32_t too_big[] = {1, 600};
    s = fastslow_agent_set_instruction(agent, too_big, 2);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "outside the vocabulary of 512"),
          "token 600: %d", s);
    s = fastslow_agent_notice(agent, too_big, 1);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "notice before set_instruction"),
          "notice first: %d", s);

    const uint32_t instruction[] = {1, 17, 42, 99, 7};
    const uint32_t notice[] = {1, 300, 301};
    CHECK(fastslow_agent_set_instruction(agent, instruction, 5) == FASTSLOW_OK, "instruction");

    /* The main episode: 12 ticks, a notice after tick 5. */
    for (unsigned t = 0; t < 12; t++) {
        make_frame(frame, 512, t);
        ego.speed = 0.5f * (float)t;
        ego.target[0] = 5.0f;
        ego.target[1] = 0.25f * (float)t;
        s = fastslow_agent_tick(agent, frame, 512, &ego, wp, 10, &ti);
        CHECK(s == FASTSLOW_OK, "tick %u: %d", t, s);
        /* Between ticks (records the next one ahead where the backend does). */
        CHECK(fastslow_agent_prepare(agent) == FASTSLOW_OK, "prepare after tick %u", t);
        CHECK(ti.tick == t && ti.fresh, "tick %u: counter %llu fresh %d", t,
              (unsigned long long)ti.tick, ti.fresh);
        unsigned want_slow = t == 0 || t == 6 ? FASTSLOW_SLOW_REBUILD
                             : (t == 4 || t == 10) ? FASTSLOW_SLOW_APPEND
                                                   : FASTSLOW_SLOW_NONE;
        unsigned want_reason = t == 0 ? FASTSLOW_REASON_INSTRUCTION
                               : t == 6 ? FASTSLOW_REASON_NOTICE
                                        : FASTSLOW_REASON_NONE;
        CHECK(ti.slow == want_slow && ti.slow_reason == want_reason, "tick %u: slow %u reason %u", t,
              ti.slow, ti.slow_reason);
        CHECK((ti.slow == FASTSLOW_SLOW_NONE) == isnan(ti.end_prob), "tick %u: end_prob %g", t,
              ti.end_prob);
        CHECK((ti.slow == FASTSLOW_SLOW_NONE) == !ti.has_backbone_waypoints, "tick %u", t);
        CHECK(!isnan(ti.expert_ms) && ti.total_ms >= ti.expert_ms && ti.latency_ms > 0.0,
              "tick %u: times", t);
        CHECK(ti.command_tick == (int64_t)t && !ti.slow_busy && !ti.degraded &&
                  ti.completed == (ti.slow != FASTSLOW_SLOW_NONE),
              "tick %u: command tick %lld busy %d degraded %d completed %u", t,
              (long long)ti.command_tick, ti.slow_busy, ti.degraded, ti.completed);
        int finite = 1;
        for (int i = 0; i < 10; i++) finite &= isfinite(wp[i]) != 0;
        CHECK(finite, "tick %u: waypoints finite", t);
        printf("tick %u slow %u reason %u visible %llu stale %llu wp", t, ti.slow, ti.slow_reason,
               (unsigned long long)ti.visible_frames, (unsigned long long)ti.staleness_ticks);
        for (int i = 0; i < 10; i++) printf(" %.9g", wp[i]);
        printf("\n");
        if (t == 5) {
            CHECK(fastslow_agent_notice(agent, notice, 3) == FASTSLOW_OK, "notice");
        }
    }

    /* Bad tick input is refused and changes nothing. */
    s = fastslow_agent_tick(agent, frame, 511, &ego, wp, 10, &ti);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "frame has 511 values, expected 512"),
          "short frame: %d", s);
    s = fastslow_agent_tick(agent, frame, 512, &ego, wp, 9, &ti);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "holds 9 floats"), "small buffer: %d", s);
    s = fastslow_agent_tick(agent, NULL, 512, &ego, wp, 10, &ti);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "`frame` is NULL"), "NULL frame: %d", s);
    frame[3] = NAN;
    s = fastslow_agent_tick(agent, frame, 512, &ego, wp, 10, &ti);
    CHECK(s == FASTSLOW_ERR_INPUT && contains(fastslow_last_error(), "frame value 3 is NaN"), "NaN: %d", s);
    make_frame(frame, 512, 12);
    s = fastslow_agent_tick(agent, frame, 512, NULL, wp, 10, NULL);
    CHECK(s == FASTSLOW_OK, "NULL ego and info: %d", s);

    /* fp16 frames give the same command as the same values in fp32. */
    FastslowAgent *a16 = NULL, *a32 = NULL;
    CHECK(fastslow_agent_create(model, NULL, &a16) == FASTSLOW_OK, "create f16");
    CHECK(fastslow_agent_create(model, NULL, &a32) == FASTSLOW_OK, "create f32");
    fastslow_agent_set_instruction(a16, instruction, 5);
    fastslow_agent_set_instruction(a32, instruction, 5);
    uint16_t half[512];
    for (size_t i = 0; i < 512; i++) {
        int k = (int)(i % 33) - 16; /* k / 32 is exact in fp16 and fp32 */
        frame[i] = (float)k / 32.0f;
        /* fp16 bits of k / 32: sign, exponent and mantissa by hand. */
        if (k == 0) {
            half[i] = 0;
        } else {
            int m = k < 0 ? -k : k, e = 0;
            while ((m >> e) > 1) e++;
            unsigned mant = (unsigned)((m << (10 - e)) & 0x3ff);
            half[i] = (uint16_t)((k < 0 ? 0x8000u : 0u) | ((unsigned)(e - 5 + 15) << 10) | mant);
        }
    }
    float w16[10], w32[10];
    CHECK(fastslow_agent_tick_f16(a16, half, 512, NULL, w16, 10, NULL) == FASTSLOW_OK, "tick f16");
    CHECK(fastslow_agent_tick(a32, frame, 512, NULL, w32, 10, NULL) == FASTSLOW_OK, "tick f32");
    CHECK(memcmp(w16, w32, sizeof w16) == 0, "f16 and f32 frames agree: %g vs %g", w16[0], w32[0]);
    fastslow_agent_destroy(a16);
    fastslow_agent_destroy(a32);

    /* Legacy: a recompute every second tick, the command replayed between. */
    FastslowAgentConfig lcfg = cfg;
    lcfg.mode = FASTSLOW_MODE_LEGACY;
    FastslowAgent *legacy = NULL;
    CHECK(fastslow_agent_create(model, &lcfg, &legacy) == FASTSLOW_OK, "create legacy");
    fastslow_agent_set_instruction(legacy, instruction, 5);
    float prev[10] = {0};
    for (unsigned t = 0; t < 4; t++) {
        make_frame(frame, 512, t);
        CHECK(fastslow_agent_tick(legacy, frame, 512, NULL, wp, 10, &ti) == FASTSLOW_OK, "legacy %u", t);
        CHECK(ti.fresh == (t % 2 == 0), "legacy tick %u fresh %d", t, ti.fresh);
        CHECK(ti.slow == (t % 2 == 0 ? FASTSLOW_SLOW_RECOMPUTE : FASTSLOW_SLOW_NONE), "legacy %u slow %u",
              t, ti.slow);
        if (t % 2 == 1) CHECK(memcmp(prev, wp, sizeof wp) == 0, "legacy tick %u replays", t);
        memcpy(prev, wp, sizeof wp);
    }
    fastslow_agent_destroy(legacy);

    /* Async execution (the default): ticks never wait for the slow system. */
    FastslowAgent *async_agent = NULL;
    CHECK(fastslow_agent_create(model, NULL, &async_agent) == FASTSLOW_OK, "create async");
    CHECK(fastslow_agent_set_instruction(async_agent, instruction, 5) == FASTSLOW_OK, "async instruction");
    unsigned rebuilt = 0, published = 0;
    for (unsigned t = 0; t < 10; t++) {
        make_frame(frame, 512, t);
        s = fastslow_agent_tick(async_agent, frame, 512, NULL, wp, 10, &ti);
        CHECK(s == FASTSLOW_OK && ti.tick == t && ti.fresh, "async tick %u: %d", t, s);
        rebuilt += ti.slow == FASTSLOW_SLOW_REBUILD;
        published += ti.completed;
        CHECK(fastslow_agent_wait_slow_idle(async_agent) == FASTSLOW_OK, "wait idle");
    }
    CHECK(rebuilt == 1 && published == 3, "async: %u rebuilds, %u jobs finished", rebuilt, published);
    CHECK(fastslow_agent_degraded(async_agent) == NULL, "healthy: %s", fastslow_agent_degraded(async_agent));
    CHECK(fastslow_agent_degraded(NULL) == NULL && contains(fastslow_last_error(), "`agent` is NULL"),
          "degraded(NULL)");
    fastslow_agent_destroy(async_agent);

    /* Reset: a new episode needs a new instruction. */
    CHECK(fastslow_agent_reset(agent) == FASTSLOW_OK, "reset");
    s = fastslow_agent_tick(agent, frame, 512, NULL, wp, 10, &ti);
    CHECK(s == FASTSLOW_ERR_INPUT, "tick after reset: %d", s);

    /* The agent keeps the model alive. */
    fastslow_model_free(model);
    CHECK(fastslow_agent_set_instruction(agent, instruction, 5) == FASTSLOW_OK, "instruction after free");
    make_frame(frame, 512, 0);
    s = fastslow_agent_tick(agent, frame, 512, NULL, wp, 10, &ti);
    CHECK(s == FASTSLOW_OK && ti.tick == 0 && ti.slow == FASTSLOW_SLOW_REBUILD, "tick after free: %d", s);
    fastslow_agent_destroy(agent);
    fastslow_agent_destroy(NULL);
    fastslow_model_free(NULL);

    printf("%d passed, %d failed\n", passed, failed);
    return failed == 0 ? 0 : 1;
}
