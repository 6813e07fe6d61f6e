# liploc preprocess as a Kubernetes indexed Job: completion index I of N runs shard I/N,
# the equivalent of the Slurm array in slurm-array.sh. The image holds target/release/.
apiVersion: batch/v1
kind: Job
metadata:
  name: liploc-preprocess-08
spec:
  completions: 8
  parallelism: 8
  completionMode: Indexed
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: preprocess
          image: liploc:latest
          command: ["bash", "-c"]
          args:
            - >-
              liploc-preprocess --dataset kitti --root /data/kitti --sequence 08
              --shard "${JOB_COMPLETION_INDEX}/8" --out /work/frames/08.shard${JOB_COMPLETION_INDEX}.mcap -q
          resources:
            requests: {cpu: "8", memory: 8Gi}
          volumeMounts:
            - {name: kitti, mountPath: /data/kitti, readOnly: true}
            - {name: work, mountPath: /work}
      volumes:
        - name: kitti
          persistentVolumeClaim: {claimName: kitti}
        - name: work
          persistentVolumeClaim: {claimName: liploc-work}
