/* The kernels' threads: `threads` copies of a worker on one job, the calling thread one of
   them. Workers take the job's pieces (planes, bands, blocks of rays) from a shared counter
   until none is left, so every output is computed whole by one thread and the results do not
   depend on the number of threads. Plain pthreads: nothing spins while waiting. */
#ifndef RAYMVS_PARALLEL_H
#define RAYMVS_PARALLEL_H

#include <pthread.h>

#define MAX_THREADS 256

/* the next piece of a job for a worker to take (counter: the job's shared int) */
static inline int take_piece(int *counter) {
    return __atomic_fetch_add(counter, 1, __ATOMIC_RELAXED);
}

/* run worker(job) on `threads` threads (clamped to 1..MAX_THREADS; fewer if the system
   refuses to start more) and wait for all of them */
static void run_workers(void *(*worker)(void *), void *job, int threads) {
    pthread_t tid[MAX_THREADS];
    if (threads < 1) threads = 1;
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    int started = 1;
    for (int t = 1; t < threads; t++, started++)
        if (pthread_create(&tid[t], 0, worker, job)) break;
    worker(job);
    for (int t = 1; t < started; t++) pthread_join(tid[t], 0);
}

#endif
