// c10d behind a C ABI; see shim.h for the contract and ../README.md for why Gloo's headers are
// vendored.
#include "shim.h"

#include <chrono>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <mutex>
#include <string>
#include <vector>

#include <ATen/ATen.h>
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>
#include <torch/csrc/distributed/c10d/Work.hpp>
#ifdef MD4ALL_DIST_WITH_NCCL
#include <torch/csrc/distributed/c10d/ProcessGroupNCCL.hpp>
#endif

struct md4all_dist_store {
  c10::intrusive_ptr<c10d::Store> store;
};

struct md4all_dist_group {
  c10::intrusive_ptr<c10d::Backend> backend;
  std::chrono::milliseconds timeout;
};

namespace {

char* copy_message(const std::string& message) {
  char* out = static_cast<char*>(std::malloc(message.size() + 1));
  // NULL means success to the caller, so an error must never come back as NULL; Rust aborts on
  // allocation failure too.
  if (out == nullptr) {
    std::abort();
  }
  std::memcpy(out, message.c_str(), message.size() + 1);
  return out;
}

// c10::Error::what() carries a C++ backtrace; what_without_backtrace() is the part a user can
// act on.
std::string describe(const std::exception& e) {
  if (auto* c10 = dynamic_cast<const c10::Error*>(&e)) {
    return c10->what_without_backtrace();
  }
  return e.what();
}

// Runs `body`, turning anything it throws into an owned message.
template <typename F>
char* guarded(F&& body) {
  try {
    body();
    return nullptr;
  } catch (const std::exception& e) {
    return copy_message(describe(e));
  } catch (...) {
    return copy_message("unknown C++ exception");
  }
}

std::vector<at::Tensor> gather(md4all_dist_tensor* const* tensors, size_t count) {
  std::vector<at::Tensor> out;
  out.reserve(count);
  for (size_t i = 0; i < count; ++i) {
    TORCH_CHECK(tensors[i] != nullptr, "tensor ", i, " is null");
    const at::Tensor& t = *tensors[i];
    TORCH_CHECK(t.defined(), "tensor ", i, " is undefined");
    // Gloo reads data_ptr() as numel() packed elements, so a strided view would send (and
    // overwrite) the wrong memory rather than fail.
    TORCH_CHECK(t.is_contiguous(), "tensor ", i, " is not contiguous");
    out.push_back(t);
  }
  return out;
}

// One collective per tensor: c10d's list argument means "the same buffer on several local
// devices", not "several buffers", so it must hold exactly one tensor here. All are enqueued
// before any wait, so the backend can overlap them; every Work is waited for even after a
// failure, so none is left running when the caller sees the error.
// Serializes the launch of every collective in this process. Enqueueing records the collective
// in libtorch's flight recorder, one per process and shared by all its groups, and the recorder
// registers a group on its first collective by inserting into a std::map outside its own lock
// (recordWithResetEnabled in torch/csrc/distributed/c10d/FlightRecorderDetail.hpp). Two groups
// of one process (ranks run as threads, or a job with several groups) launching at once could
// corrupt that map. Only the enqueue is held, never the wait, so collectives still overlap.
std::mutex& launch_mutex() {
  static std::mutex m;
  return m;
}

template <typename Launch>
void run_each(
    md4all_dist_group* group,
    md4all_dist_tensor* const* tensors,
    size_t count,
    Launch&& launch) {
  std::vector<at::Tensor> inputs = gather(tensors, count);
  std::vector<c10::intrusive_ptr<c10d::Work>> works;
  works.reserve(inputs.size());
  std::string first_error;
  for (size_t i = 0; i < inputs.size(); ++i) {
    std::vector<at::Tensor> one{inputs[i]};
    try {
      std::lock_guard<std::mutex> lock(launch_mutex());
      works.push_back(launch(one));
    } catch (const std::exception& e) {
      first_error = "tensor " + std::to_string(i) + ": " + describe(e);
      break;
    }
  }
  for (size_t i = 0; i < works.size(); ++i) {
    try {
      works[i]->wait(group->timeout);
    } catch (const std::exception& e) {
      if (first_error.empty()) {
        first_error = "tensor " + std::to_string(i) + ": " + describe(e);
      }
    }
  }
  if (!first_error.empty()) {
    throw std::runtime_error(first_error);
  }
}

} // namespace

extern "C" {

void md4all_dist_free_error(char* error) {
  std::free(error);
}

char* md4all_dist_store_new(
    const char* host,
    uint16_t port,
    int is_server,
    int world_size,
    int64_t timeout_ms,
    md4all_dist_store** out) {
  return guarded([&] {
    TORCH_CHECK(out != nullptr && host != nullptr, "null argument");
    TORCH_CHECK(world_size > 0, "world size must be positive, got ", world_size);
    c10d::TCPStoreOptions opts;
    opts.port = port;
    opts.isServer = is_server != 0;
    opts.numWorkers = static_cast<size_t>(world_size);
    // As torch.distributed's env:// rendezvous does: the server returns once every rank has
    // connected, so a missing rank shows up here, within the timeout.
    opts.waitWorkers = true;
    opts.timeout = std::chrono::milliseconds(timeout_ms);
    auto store = c10::make_intrusive<c10d::TCPStore>(std::string(host), opts);
    *out = new md4all_dist_store{std::move(store)};
  });
}

void md4all_dist_store_free(md4all_dist_store* store) {
  delete store;
}

char* md4all_dist_group_new(
    md4all_dist_store* store,
    int backend,
    int rank,
    int world_size,
    int64_t timeout_ms,
    md4all_dist_group** out) {
  return guarded([&] {
    TORCH_CHECK(out != nullptr && store != nullptr, "null argument");
    TORCH_CHECK(
        rank >= 0 && rank < world_size,
        "rank ",
        rank,
        " is outside the world of size ",
        world_size);
    auto timeout = std::chrono::milliseconds(timeout_ms);
    c10::intrusive_ptr<c10d::Backend> pg;
    if (backend == MD4ALL_DIST_GLOO) {
      // create_default picks the transport device as torch.distributed does: the interfaces in
      // GLOO_SOCKET_IFNAME, else this host's name, else loopback.
      auto opts = c10d::ProcessGroupGloo::Options::create_default(timeout);
      pg = c10::make_intrusive<c10d::ProcessGroupGloo>(store->store, rank, world_size, opts);
    } else if (backend == MD4ALL_DIST_NCCL) {
#ifdef MD4ALL_DIST_WITH_NCCL
      auto opts = c10d::ProcessGroupNCCL::Options::create();
      opts->timeout = timeout;
      pg = c10::make_intrusive<c10d::ProcessGroupNCCL>(store->store, rank, world_size, opts);
#else
      TORCH_CHECK(false, "this build has no NCCL backend (cargo feature `nccl`)");
#endif
    } else {
      TORCH_CHECK(false, "unknown backend ", backend);
    }
    *out = new md4all_dist_group{std::move(pg), timeout};
  });
}

void md4all_dist_group_free(md4all_dist_group* group) {
  // ~ProcessGroupGloo waits for its queue and joins its threads; it does not throw, but a
  // throwing destructor elsewhere must still not unwind into Rust.
  try {
    delete group;
  } catch (...) {
  }
}

char* md4all_dist_all_reduce_sum(
    md4all_dist_group* group,
    md4all_dist_tensor* const* tensors,
    size_t count) {
  return guarded([&] {
    TORCH_CHECK(group != nullptr, "null group");
    run_each(group, tensors, count, [&](std::vector<at::Tensor>& one) {
      c10d::AllreduceOptions opts;
      opts.reduceOp = c10d::ReduceOp::SUM;
      opts.timeout = group->timeout;
      return group->backend->allreduce(one, opts);
    });
  });
}

char* md4all_dist_broadcast(
    md4all_dist_group* group,
    md4all_dist_tensor* const* tensors,
    size_t count,
    int root) {
  return guarded([&] {
    TORCH_CHECK(group != nullptr, "null group");
    run_each(group, tensors, count, [&](std::vector<at::Tensor>& one) {
      c10d::BroadcastOptions opts;
      opts.rootRank = root;
      opts.rootTensor = 0;
      opts.timeout = group->timeout;
      return group->backend->broadcast(one, opts);
    });
  });
}

char* md4all_dist_barrier(md4all_dist_group* group) {
  return guarded([&] {
    TORCH_CHECK(group != nullptr, "null group");
    c10d::BarrierOptions opts;
    opts.timeout = group->timeout;
    c10::intrusive_ptr<c10d::Work> work;
    {
      std::lock_guard<std::mutex> lock(launch_mutex());
      work = group->backend->barrier(opts);
    }
    work->wait(group->timeout);
  });
}

} // extern "C"
