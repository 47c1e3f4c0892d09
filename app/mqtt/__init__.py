"""MQTT (SPEC §14): a station publishes its poses and its status to a broker; `rfid-pose fleet` reads
every station's back. Topics and payloads in `topics`, the bounded outbox in `outbox`, the broker
connection in `broker`, the station's publisher in `publisher`."""
