#include "core/util/heap_stats.h"

#include <dlfcn.h>

#include <cstddef>

namespace depth {

std::optional<HeapStats> ReadHeapStats() {
  // int MallocExtension_GetNumericProperty(const char*, size_t*), gperftools' C API.
  using GetProperty = int (*)(const char*, size_t*);
  static const auto get = reinterpret_cast<GetProperty>(dlsym(RTLD_DEFAULT, "MallocExtension_GetNumericProperty"));
  if (get == nullptr) return std::nullopt;
  HeapStats s;
  size_t v = 0;
  if (!get("generic.current_allocated_bytes", &v)) return std::nullopt;
  s.allocated_bytes = v;
  if (get("generic.heap_size", &v)) s.heap_bytes = v;
  if (get("tcmalloc.pageheap_free_bytes", &v)) s.free_bytes = v;
  if (get("tcmalloc.pageheap_unmapped_bytes", &v)) s.unmapped_bytes = v;
  return s;
}

}  // namespace depth
