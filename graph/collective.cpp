#include "graph/collective.h"

#include <atomic>

namespace clg {
namespace {
std::atomic<Collective*> g_collective{nullptr};
}

Collective* collective() { return g_collective.load(); }
void set_collective(Collective* c) { g_collective.store(c); }

SampleMap sample_map() {
  Collective* c = collective();
  if (!c || c->size() <= 1) return {};
  return {c->size(), c->rank()};
}

}  // namespace clg
