// C interface to c10d for the md4all-distributed crate.
//
// Every function that can fail returns NULL on success or an error message allocated with
// malloc, which the caller releases with md4all_dist_free_error. No C++ exception crosses this
// boundary. Tensor arguments are `at::Tensor*`, which is what tch's `C_tensor*` points to
// (torch-sys's libtch/torch_api.h: `typedef torch::Tensor *tensor;`).
#pragma once

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
namespace at {
class Tensor;
}
typedef at::Tensor md4all_dist_tensor;
extern "C" {
#else
typedef struct md4all_dist_tensor md4all_dist_tensor;
#endif

typedef struct md4all_dist_store md4all_dist_store;
typedef struct md4all_dist_group md4all_dist_group;

// Backends accepted by md4all_dist_group_new.
#define MD4ALL_DIST_GLOO 0
#define MD4ALL_DIST_NCCL 1

void md4all_dist_free_error(char* error);

// Rank 0 (is_server != 0) listens on `port` and waits until `world_size` clients, itself
// included, have connected; the others connect to host:port. Both give up after timeout_ms.
char* md4all_dist_store_new(
    const char* host,
    uint16_t port,
    int is_server,
    int world_size,
    int64_t timeout_ms,
    md4all_dist_store** out);
void md4all_dist_store_free(md4all_dist_store* store);

// Creates a process group on `store` (which it keeps alive) and runs its rendezvous.
char* md4all_dist_group_new(
    md4all_dist_store* store,
    int backend,
    int rank,
    int world_size,
    int64_t timeout_ms,
    md4all_dist_group** out);
// Waits for queued work to finish, then joins the backend's threads.
void md4all_dist_group_free(md4all_dist_group* group);

// In-place sum over all ranks, one collective per tensor (the tensors may differ in shape and
// dtype). Waits for all of them.
char* md4all_dist_all_reduce_sum(
    md4all_dist_group* group,
    md4all_dist_tensor* const* tensors,
    size_t count);
// Every rank's tensors[i] receives root's tensors[i].
char* md4all_dist_broadcast(
    md4all_dist_group* group,
    md4all_dist_tensor* const* tensors,
    size_t count,
    int root);
char* md4all_dist_barrier(md4all_dist_group* group);

#ifdef __cplusplus
}
#endif
