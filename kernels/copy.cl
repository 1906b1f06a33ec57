// The memory-traffic floor for benchmarks: copy one element per work-item. Defines: none.
kernel void copy_elements(global const float *src, global float *dst)
{
    size_t i = get_global_id(0);
    dst[i] = src[i];
}
