// What the process's allocator holds, as tcmalloc reports it: the bytes the program has allocated
// and the freed pages tcmalloc keeps mapped for reuse. RSS alone cannot tell a leak (allocated
// bytes that grow) from an allocator that keeps the high-water mark of concurrent allocations (free
// bytes that grow); these two can. Read through tcmalloc's C API found at run time, so a binary
// without tcmalloc (the sanitizer builds bring their own allocator) simply has none.
#pragma once

#include <cstdint>
#include <optional>

namespace depth {

struct HeapStats {
  uint64_t allocated_bytes = 0;  // held by the program (generic.current_allocated_bytes)
  uint64_t heap_bytes = 0;       // reserved from the OS by the allocator (generic.heap_size)
  uint64_t free_bytes = 0;       // free, still mapped: counts in RSS (tcmalloc.pageheap_free_bytes)
  uint64_t unmapped_bytes = 0;   // free and given back to the OS (tcmalloc.pageheap_unmapped_bytes)
};

// nullopt when the process does not run on tcmalloc.
std::optional<HeapStats> ReadHeapStats();

}  // namespace depth
